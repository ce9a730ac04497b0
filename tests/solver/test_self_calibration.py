"""The self-calibration against frames changed by a known gain, vignetting and pose: the shipped TUM frame on its
own depth, rendered by the numpy simulator through the simulated rig's lens at f/22 and f/4, then moved (exact
resampling), darkened toward the corners and scaled."""

from __future__ import annotations

import numpy as np
import pytest

from capture_agent.sim.optics import render_defocus
from defocus_common.errors import InputError
from defocus_common.resample import Similarity, sample
from defocus_common.sample import fill_invalid_nearest, load_sample_scene
from defocus_common.scene import LensInfo
from defocus_common.solve_options import SolveOptions
from depth_server.solver.hypotheses import widest_coc_px
from depth_server.solver.self_calibration import calibrate_bracket, calibrate_frame, corrected_frame

H, W = 480, 640
LENS = LensInfo(0.05, 0.8, 0.05 / 525.0)  # the simulated rig's: 50 mm, focused at 0.8 m, the TUM frame's pitch


@pytest.fixture(scope="module")
def bracket():
    sample_scene = load_sample_scene()
    depth = np.maximum(fill_invalid_nearest(sample_scene.depth_m), 0.8)
    aif = render_defocus(sample_scene.rgb_linear, depth, LENS.at(22.0))
    blurred = render_defocus(sample_scene.rgb_linear, depth, LENS.at(4.0))
    return aif, blurred, widest_coc_px([LENS.at(22.0), LENS.at(4.0)], "far", None, None)


def _changed(image, pose: Similarity, gain=(1.0, 1.0, 1.0), corner: float = 1.0) -> np.ndarray:
    """``image`` as a frame whose pixel pose(x) shows what the AIF's pixel x shows, with gains and a vignetting
    1 − (1 − corner)·ρ⁴."""
    y, x = np.mgrid[0:H, 0:W]
    rho2 = ((x - (W - 1) / 2) ** 2 + (y - (H - 1) / 2) ** 2) / (((W - 1) / 2) ** 2 + ((H - 1) / 2) ** 2)
    field = 1.0 - (1.0 - corner) * rho2**2
    return (sample(image, pose.inverse()) * field[..., None] * np.asarray(gain)).astype(np.float32)


@pytest.mark.parametrize(
    ("pose", "gain", "corner"),
    [
        (Similarity((0.6, -0.35)), (1.0, 1.0, 1.0), 1.0),
        (Similarity((-2.4, 1.7), -0.2), (1.0, 1.0, 1.0), 1.0),
        (Similarity(), (1.06, 1.03, 0.93), 1.0),
        (Similarity(), (1.0, 1.0, 1.0), 0.6),
        (Similarity((1.3, 0.8), 0.1), (0.9, 0.88, 1.1), 0.7),
    ],
)
def test_the_fit_measures_what_was_applied(bracket, pose, gain, corner):
    aif, blurred, widest = bracket
    found = calibrate_frame(aif, _changed(blurred, pose, gain, corner), widest)
    assert found.registered
    assert found.pose.shift_px == pytest.approx(pose.shift_px, abs=0.05)
    assert found.pose.rotation_deg == pytest.approx(pose.rotation_deg, abs=0.01)
    assert found.pose.scale == pytest.approx(1.0, abs=2e-4)
    assert found.gain == pytest.approx(gain, rel=5e-3)
    assert found.corner_illumination == pytest.approx(corner, rel=0.02)


def test_a_frame_moved_back_matches_the_one_that_was_never_moved(bracket):
    aif, blurred, widest = bracket
    found = calibrate_frame(aif, _changed(blurred, Similarity((1.3, 0.8), 0.1), (0.9, 0.88, 1.1), 0.7), widest)
    back = corrected_frame(_changed(blurred, Similarity((1.3, 0.8), 0.1), (0.9, 0.88, 1.1), 0.7), found)
    inner = (slice(12, -12), slice(12, -12))
    error = np.abs(back[inner] - blurred[inner]).mean() / blurred[inner].mean()
    assert error < 0.005  # unchanged, the frames' mean residual is what defocus leaves: ~1e-3
    assert found.warnings(22.0, (H, W)) == []


def test_a_large_shift_is_found_and_said(bracket):
    aif, blurred, widest = bracket
    found = calibrate_frame(aif, _changed(blurred, Similarity((25.0, -6.0))), widest, f_number=4.0)
    assert found.registered and found.pose.shift_px == pytest.approx((25.0, -6.0), abs=0.1)
    (warning,) = found.warnings(22.0, (H, W))
    assert "f/4 sits up to 25.7 px from f/22: the camera moved between f/22 and f/4" in warning


def test_an_implausible_gain_is_said(bracket):
    aif, blurred, widest = bracket
    found = calibrate_frame(aif, _changed(blurred, Similarity(), (1.6, 1.6, 1.6)), widest, f_number=4.0)
    assert found.gain == pytest.approx((1.6, 1.6, 1.6), rel=5e-3)
    (warning,) = found.warnings(22.0, (H, W))
    assert warning.startswith("f/4 got 1.60× the light its metadata says in R")


def test_another_scene_is_not_registered_and_the_solve_is_refused_in_one_line(bracket):
    aif, blurred, widest = bracket
    other = np.ascontiguousarray(blurred[::-1, ::-1])  # the same light, another picture
    found = calibrate_frame(aif, other, widest, name="f4.npy", f_number=4.0)
    assert not found.registered and "does not match the AIF" in found.reason
    with pytest.raises(InputError, match=r"^no blurred frame could be registered to the AIF f/22") as error:
        calibrate_bracket(aif, [("f4.npy", 4.0, other)], widest, 22.0)
    assert "\n" not in str(error.value) and "f/4: it does not match the AIF" in str(error.value)


def test_a_subject_that_moved_is_marked_and_the_rest_still_registers(bracket):
    aif, blurred, widest = bracket
    moved = blurred.copy()
    moved[120:360, 80:240] = blurred[120:360, 320:480]  # something else where a subject stood
    found = calibrate_frame(aif, moved, widest)
    assert found.registered and found.pose.shift_px == pytest.approx((0.0, 0.0), abs=0.05)
    assert found.outliers is not None
    assert found.outliers[160:320, 120:200].mean() > 0.9  # the inside of the patch
    assert found.outliers[:, 400:].mean() < 0.05  # and not the rest


def test_an_unchanged_frame_is_left_nearly_as_it_is(bracket):
    aif, blurred, widest = bracket
    found = calibrate_frame(aif, blurred, widest)
    assert found.pose.shift_px == pytest.approx((0.0, 0.0), abs=0.01)
    assert found.gain == pytest.approx((1.0, 1.0, 1.0), abs=1e-3)
    assert found.corner_illumination == pytest.approx(1.0, abs=0.01)


def test_the_widest_coc_follows_the_depth_range():
    lens = LENS.at(4.0)
    assert widest_coc_px([lens], "far", None, None) == pytest.approx(lens.coc_scale_px)
    near = widest_coc_px([lens], "near", 0.5 * lens.focus_distance_m, None)
    assert near == pytest.approx(lens.coc_scale_px)  # |1 − F/(F/2)| = 1
    assert widest_coc_px([lens], "far", None, 2 * lens.focus_distance_m) == pytest.approx(lens.coc_scale_px / 2)


def test_self_calibrate_is_an_option_with_on_and_off():
    assert SolveOptions().self_calibrate == "on"
    with pytest.raises(InputError, match="self_calibrate must be one of"):
        SolveOptions(self_calibrate="maybe")


def _scene(aif: np.ndarray, blurred: np.ndarray):
    from defocus_common.scene import FrameInfo, Scene, SceneInfo

    frames = (
        FrameInfo("aif.npy", 22.0, 0.25, 100.0, "aif", 1.0),
        FrameInfo("f4.npy", 4.0, 0.008, 100.0, "blurred", 1.0),
    )
    info = SceneInfo("tum-1", "tum", "2026-12-22T10:00:00+00:00", LENS, frames, diffraction=False)
    return Scene(info, {"aif.npy": aif.astype(np.float32), "f4.npy": blurred}, None)


def test_a_solve_reads_the_frame_moved_back_and_says_what_it_found(bracket, tmp_path):
    import json

    from defocus_common.solve_options import SolveRequest
    from depth_server.evaluation.metrics import depth_metrics
    from depth_server.outputs.results import write_outputs
    from depth_server.solver.scene_solve import solve_scene

    aif, blurred, _ = bracket
    truth = np.maximum(fill_invalid_nearest(load_sample_scene().depth_m), 0.8)
    moved = _scene(aif, _changed(blurred, Similarity((1.3, -0.8)), (1.05, 1.05, 1.05)))
    solved = solve_scene(moved)
    (found,) = solved.calibration.calibrations
    assert found.pose.shift_px == pytest.approx((1.3, -0.8), abs=0.05) and found.gain[1] == pytest.approx(1.05, 2e-3)
    trusting = solve_scene(moved, SolveRequest(SolveOptions(self_calibrate="off")))
    assert trusting.calibration is None
    inner = (slice(16, -16), slice(16, -16))
    calibrated = depth_metrics(solved.result.depth_m[inner], truth[inner]).abs_rel
    assert calibrated < 0.5 * depth_metrics(trusting.result.depth_m[inner], truth[inner]).abs_rel
    write_outputs(tmp_path / "out", moved, solved)
    record = json.loads((tmp_path / "out" / "solve.json").read_text())
    (doc,) = record["self_calibration"]
    assert doc["file"] == "f4.npy" and doc["shift_px"] == pytest.approx([1.3, -0.8], abs=0.05)
    assert record["warnings"] == [] and record["timings"]["self_calibration_s"] > 0
    report = (tmp_path / "out" / "report.html").read_text()
    assert "<h2>Self-calibration</h2>" in report and "({:+.2f}, {:+.2f})".format(*doc["shift_px"]) in report


def test_a_small_frame_is_solved_without_it_and_the_notes_say_why():
    from defocus_common.solve_options import SolveRequest
    from depth_server.solver.scene_solve import solve_scene

    sample_scene = load_sample_scene()
    small = sample_scene.rgb_linear[::8, ::8]
    depth = np.full(small.shape[:2], 1.5, dtype=np.float32)
    scene = _scene(render_defocus(small, depth, LENS.at(22.0)), render_defocus(small, depth, LENS.at(4.0)))
    solved = solve_scene(scene, SolveRequest(SolveOptions(dfd_median_px=1, dfd_smooth_px=1, dfd_polish_px=1)))
    assert solved.calibration is None
    (note,) = [n for n in solved.result.notes if n.startswith("self-calibration was skipped")]
    assert "frames of 80×60 px are too small to low-pass beyond the widest CoC (8.8 px" in note


def test_a_stop_asked_while_calibrating_ends_the_solve_there(bracket):
    from depth_server.solver.frames import Stopped
    from depth_server.solver.scene_solve import solve_scene

    aif, blurred, widest = bracket
    frame = _changed(blurred, Similarity((0.6, -0.35)))
    asked: list[int] = []

    def after(n: int):
        def should_stop() -> bool:
            asked.append(1)
            return len(asked) >= n

        return should_stop

    calibrate_frame(aif, frame, widest, should_stop=after(10**6))
    stages, asked[:] = len(asked), []
    assert stages >= 5  # asked between the levels, their fits and the phase refinement
    for n in (1, stages, stages + 1):
        asked.clear()
        with pytest.raises(Stopped, match="stopped while calibrating f4.npy"):
            calibrate_bracket(aif, [("f4.npy", 4.0, frame)], widest, 22.0, should_stop=after(n))
        assert len(asked) == n  # the bracket asks once more, before moving the frame back
    asked.clear()
    solved = solve_scene(_scene(aif, frame), should_stop=after(1))
    assert solved.result.stopped and solved.calibration is None and solved.metrics is None
    assert list(solved.result.timings) == ["self_calibration_s", "total_s"] and len(asked) == 1
