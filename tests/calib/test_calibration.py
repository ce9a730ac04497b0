"""Rig calibration on synthetic views: the board rendered at known poses into both cameras."""

import json
import re

import cv2
import numpy as np
import pytest

from calib.board import BoardError, BoardSpec, write_board
from calib.cli import main
from calib.detect import ViewRejected, detect, read_gray
from calib.solve import CalibrationFailed, calibrate_camera
from capture_agent.sim.realsense import RealSensePose
from defocus_common.calibration import read_calibration

SPEC = BoardSpec()
PX_PER_M = 6000.0  # the board image: 1680×1200 px
DSLR_K = np.array([[2100.0, 0.0, 905.0], [0.0, 2104.0, 598.0], [0.0, 0.0, 1.0]])
DSLR_SIZE = (1800, 1200)
RS_K = np.array([[610.0, 0.0, 318.0], [0.0, 612.0, 244.0], [0.0, 0.0, 1.0]])
RS_SIZE = (640, 480)
RIG = RealSensePose.mounted((0.03, -0.07, 0.005), (1.0, -1.5, 0.5), None)


def _rotation(deg):
    return cv2.Rodrigues(np.radians(np.asarray(deg, np.float64)))[0]


def render(board_image, k, size, rotation, translation, supersample=4):
    """The board seen by a pinhole camera: board pixel centre (i + ½)/s metres, a plane homography,
    rendered at ``supersample``× and area-averaged down (each pixel integrates the light it receives)."""
    s = PX_PER_M
    to_board = np.array([[1 / s, 0, 0.5 / s], [0, 1 / s, 0.5 / s], [0, 0, 1]])
    fine = np.diag([supersample, supersample, 1.0]) @ k
    fine[:2, 2] = (k[:2, 2] + 0.5) * supersample - 0.5
    h = fine @ np.c_[rotation[:, :2], translation] @ to_board
    view = cv2.warpPerspective(board_image, h, (size[0] * supersample, size[1] * supersample),
                               flags=cv2.INTER_LINEAR, borderValue=255)  # fmt: skip
    return cv2.resize(view, size, interpolation=cv2.INTER_AREA)


def views(n=15, seed=0):
    """Board poses in the DSLR: 0.6–0.9 m away, tilted up to ±30°, spread so that the board reaches
    every part of the frame (as a user must: corners left unseen leave the distortion unknown there)."""
    rng = np.random.default_rng(seed)
    centre = np.array([SPEC.squares_x * SPEC.square_m / 2, SPEC.squares_y * SPEC.square_m / 2, 0.0])
    for _ in range(n):
        rotation = _rotation([rng.uniform(-30, 30), rng.uniform(-30, 30), rng.uniform(-15, 15)])
        position = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.12, 0.12), rng.uniform(0.6, 0.9)])
        yield rotation, position - rotation @ centre


def write_views(root, count=15, seed=0):
    """The board at ``count`` poses, rendered into root/dslr and root/realsense (same file stems)."""
    (root / "dslr").mkdir()
    (root / "realsense").mkdir()
    board = SPEC.image(PX_PER_M)
    for i, (rotation, translation) in enumerate(views(count, seed)):
        cv2.imwrite(str(root / "dslr" / f"view{i:02d}.png"), render(board, DSLR_K, DSLR_SIZE, rotation, translation))
        pose = RIG.from_dslr
        rs_rotation, rs_translation = pose.R @ rotation, pose.R @ translation + pose.t
        cv2.imwrite(
            str(root / "realsense" / f"view{i:02d}.png"), render(board, RS_K, RS_SIZE, rs_rotation, rs_translation)
        )
    return root


@pytest.fixture(scope="module")
def view_folders(tmp_path_factory):
    root = write_views(tmp_path_factory.mktemp("views"))
    # a view where the board is behind the photographer's back: nothing to find
    cv2.imwrite(str(root / "dslr" / "view99.png"), np.full(DSLR_SIZE[::-1], 200, np.uint8))
    return root


def test_solve_recovers_intrinsics_and_pose(view_folders, tmp_path, capsys):
    out = tmp_path / "rig.json"
    code = main(["solve", "--dslr", str(view_folders / "dslr"), "--realsense", str(view_folders / "realsense"),
                 "-o", str(out)])  # fmt: skip
    printed = capsys.readouterr()
    assert code == 0, printed.err
    assert "rejected view view99.png: 0 ChArUco corners found" in printed.out
    cal = read_calibration(out)
    for got, want, size in ((cal.dslr, DSLR_K, DSLR_SIZE), (cal.realsense_color, RS_K, RS_SIZE)):
        assert got.size == size
        assert abs(got.K[0, 0] / want[0, 0] - 1) < 0.005 and abs(got.K[1, 1] / want[1, 1] - 1) < 0.005
        assert abs(got.K[0, 2] - want[0, 2]) < 0.005 * size[0] and abs(got.K[1, 2] - want[1, 2]) < 0.005 * size[1]
        # the lenses are distortion-free: what the fitted coefficients do to the image must be negligible
        w, h = size
        edge = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1], [w / 2, 0], [0, h / 2]], np.float64)
        ideal = cv2.undistortPoints(edge.reshape(-1, 1, 2), got.K, got.dist, P=got.K).reshape(-1, 2)
        assert np.abs(ideal - edge).max() < 0.0015 * np.hypot(w, h)  # ≤ 3 px at the very corners of 1800×1200
    error = RIG.from_dslr.inverse().then(cal.realsense_from_dslr)  # identity when exact
    assert np.linalg.norm(cal.realsense_from_dslr.t - RIG.from_dslr.t) < 0.0005  # 0.5 mm
    assert error.angle_deg < 0.08
    doc = json.loads(out.read_text())
    assert doc["dslr"]["rms_px"] < 0.5 and set(doc["dslr"]["per_view_rms_px"]) == {f"view{i:02d}" for i in range(15)}
    assert doc["board"] == SPEC.to_json() and "dslr/view99" in doc["rejected_views"]
    assert main(["check", str(out)]) == 0
    assert "valid (version 1)" in capsys.readouterr().out
    assert main(["solve", "--dslr", str(view_folders / "dslr"), "--realsense", str(view_folders / "realsense"),
                 "-o", str(out)]) == 2  # fmt: skip
    assert "never overwritten" in capsys.readouterr().err


def test_the_joint_refinement_pins_the_pose(tmp_path, capsys):
    """24 other views, where each camera's own intrinsics leave the pose 0.8 mm off (bench/calib_accuracy.py):
    refining both cameras' intrinsics with the pose brings it within 0.5 mm and 0.08°."""
    root = write_views(tmp_path, count=24, seed=2)
    out = tmp_path / "rig.json"
    assert main(["solve", "--dslr", str(root / "dslr"), "--realsense", str(root / "realsense"), "-o", str(out)]) == 0
    cal = read_calibration(out)
    got, want = cal.realsense_from_dslr, RIG.from_dslr
    assert np.linalg.norm(got.t - want.t) < 0.0005 and want.inverse().then(got).angle_deg < 0.08
    for got, want in ((cal.dslr.K, DSLR_K), (cal.realsense_color.K, RS_K)):
        assert abs(got[0, 0] / want[0, 0] - 1) < 0.001 and abs(got[1, 1] / want[1, 1] - 1) < 0.001
    # The checks a user reads without the truth: the pose's spread over refits on resampled views, and a
    # quarter of the views held out of a fit on the others.
    pose = json.loads(out.read_text())["realsense_from_dslr"]
    held, spread = pose["held_out"], pose["spread"]
    assert len(held["views"]) == 6 and held["fitted_views"] == 18
    assert held["median_rotation_deg"] < 0.2 and held["median_translation_m"] < 0.002
    assert spread["samples"] == 24 and 0 < spread["rotation_deg"] < 0.08 and spread["translation_m"] < 0.0005
    printed = capsys.readouterr().out
    assert "pose checked on 6 views left out of a fit on the other 18" in printed and "warning" not in printed


def test_a_pose_that_moves_between_refits_asks_for_more_views():
    from calib.solve import HeldOutCheck, PoseSpread, _check_lines

    held = HeldOutCheck(0.05, 0.001, {f"v{i}": (0.05, 0.001) for i in range(4)}, fitted_views=16)
    assert len(_check_lines(held, PoseSpread(0.03, 0.0002, 24))) == 2
    said = _check_lines(None, PoseSpread(0.2, 0.001, 20))
    assert "0.200° and 1.00 mm (RMS)" in said[0] and "fewer than 8 views" in said[1]
    assert said[2].startswith("warning: the pose's rotation moves by more than 0.08° between refits: add views")


def test_too_few_views_and_hidden_boards(view_folders):
    with pytest.raises(ViewRejected, match=r"view99.png: 0 ChArUco corners found, at least 8 of 24 needed"):
        detect(SPEC, read_gray(view_folders / "dslr" / "view99.png"), "view99.png")
    one = {"v": detect(SPEC, read_gray(view_folders / "dslr" / "view00.png"), "v")}
    with pytest.raises(CalibrationFailed, match="1 usable views, at least 4 needed"):
        calibrate_camera(one, "DSLR")


def test_board_print_is_true_scale(tmp_path):
    pdf, board_json = write_board(SPEC, tmp_path / "board.pdf", dpi=150)
    box = re.search(rb"MediaBox \[ ?0 0 ([\d.]+) ([\d.]+) ?\]", pdf.read_bytes())
    width_mm = float(box.group(1)) / 72 * 25.4
    assert width_mm == pytest.approx(280 + 30, abs=0.5)  # 7 squares of 40 mm plus two 15 mm margins
    assert BoardSpec.read(board_json) == SPEC
    png, _ = write_board(SPEC, tmp_path / "board.png", dpi=150)  # same board: BOARD.json is kept
    page = cv2.imread(str(png), cv2.IMREAD_GRAYSCALE)
    found = detect(SPEC, page, "board.png")
    assert len(found.ids) == SPEC.corners
    # corners sit square_m apart on paper: 40 mm at 150 dpi is 236.2 px
    spacing = np.linalg.norm(found.image_points[1] - found.image_points[0])
    assert spacing == pytest.approx(40 / 25.4 * 150, rel=0.01)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"squares_x": 2}, "squares_x must be an integer in"),
        ({"marker_m": 0.05}, "marker_m .* must be smaller"),
        ({"dictionary": "DICT_9X9_1"}, "unknown ArUco dictionary"),
        ({"squares_x": 20, "squares_y": 20, "dictionary": "DICT_4X4_50"}, "do not fit"),
    ],
)
def test_bad_boards(kwargs, message):
    with pytest.raises(BoardError, match=message):
        BoardSpec(**kwargs)


def test_bad_board_file_and_cli_errors(tmp_path, capsys):
    (tmp_path / "BOARD.json").write_text('{"squares_x": 7, "size": 3}')
    with pytest.raises(BoardError, match="unknown keys"):
        BoardSpec.read(tmp_path / "BOARD.json")
    assert main(["board", "-o", str(tmp_path / "b.svg")]) == 2
    assert "must end in .pdf or .png" in capsys.readouterr().err
    (tmp_path / "bad.json").write_text('{"version": 1}')
    assert main(["check", str(tmp_path / "bad.json")]) == 2
    assert "dslr is missing" in capsys.readouterr().err
