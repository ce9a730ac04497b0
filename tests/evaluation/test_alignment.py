"""Ground-truth alignment: reprojection against analytic planes, and the calibration file's checks."""

import copy
import json

import cv2
import numpy as np
import pytest

from capture_agent.realsense import Intrinsics
from capture_agent.sim.realsense import RealSensePose
from defocus_common.calibration import CalibrationError, parse_calibration
from defocus_common.camera import PinholeCamera, RigidTransform
from defocus_common.reproject import pixel_rays
from depth_server.evaluation.alignment import RealSenseView, prediction_in_realsense, realsense_in_dslr
from depth_server.evaluation.metrics import depth_metrics

DSLR_K = np.array([[300.0, 0.0, 95.5], [0.0, 300.0, 63.5], [0.0, 0.0, 1.0]])
DSLR_SIZE = (192, 128)
RS = Intrinsics(160, 120, 150.0, 150.0, 79.5, 59.5)
RS_K = np.array([[RS.fx, 0.0, RS.cx], [0.0, RS.fy, RS.cy], [0.0, 0.0, 1.0]])
POSE = RealSensePose.mounted((0.03, -0.07, 0.01), (2.0, -3.0, 1.0), RS)
NORMAL, OFFSET = np.array([0.15, -0.1, 1.0]) / np.linalg.norm([0.15, -0.1, 1.0]), 1.8  # plane n · X = d


def plane_depth(k, size, rotation=None, translation=None):
    """z of the plane along each pixel ray of a pinhole camera posed X_cam = R X_dslr + t (analytic)."""
    rotation = np.eye(3) if rotation is None else rotation
    translation = np.zeros(3) if translation is None else translation
    rays = pixel_rays(k, size)
    n = rotation @ NORMAL
    rays3 = np.concatenate([rays, np.ones((*rays.shape[:2], 1))], axis=-1)
    return (OFFSET + n @ translation) / (rays3 @ n)


def calibration(dist=(0.0,) * 5):
    full = DSLR_K * [[2], [2], [1]] + [[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]]
    doc = POSE.calibration(PinholeCamera(full, np.zeros(5), (384, 256)))
    doc["dslr"]["dist"] = list(dist)
    return parse_calibration(doc)


def test_perfect_and_scaled_predictions_against_an_analytic_plane():
    cal = calibration()
    # the stored DSLR model is at 2× (full resolution); the evaluation rescales it to the working size
    np.testing.assert_allclose(cal.dslr.scaled_to(DSLR_SIZE).K, DSLR_K, atol=1e-12)
    pred = plane_depth(DSLR_K, DSLR_SIZE).astype(np.float32)
    pose = cal.realsense_from_dslr
    view = RealSenseView(PinholeCamera(RS_K, np.zeros(5), (RS.width, RS.height)), pose)
    truth = plane_depth(RS_K, (RS.width, RS.height), pose.R, pose.t)
    seen = prediction_in_realsense(pred, cal, view)
    covered = seen > 0
    assert covered.mean() > 0.3  # the DSLR's narrower view covers the middle of the RealSense's
    perfect = depth_metrics(seen, truth)
    assert perfect.abs_rel < 2e-3 and perfect.delta1 == 1.0
    scaled = depth_metrics(prediction_in_realsense(pred * 1.05, cal, view), truth)
    assert scaled.abs_rel == pytest.approx(0.05, abs=0.003)


def test_distorted_dslr_rays_invert_opencv_projection():
    camera = PinholeCamera(DSLR_K, np.array([-0.25, 0.08, 0.001, -0.002, 0.0]), DSLR_SIZE)
    rays = camera.rays().reshape(-1, 2)
    pixels, _ = cv2.projectPoints(np.c_[rays, np.ones(len(rays))], np.zeros(3), np.zeros(3), camera.K, camera.dist)
    grid = np.stack(np.meshgrid(np.arange(192.0), np.arange(128.0)), -1).reshape(-1, 2)
    np.testing.assert_allclose(pixels.reshape(-1, 2), grid, atol=1e-6)


def test_undistorting_realsense_depth_recovers_the_pinhole_image():
    dist = np.array([0.12, -0.05, 0.0, 0.0, 0.0])
    camera = PinholeCamera(RS_K, dist, (RS.width, RS.height))
    pinhole = plane_depth(RS_K, camera.size).astype(np.float32)
    # the distorted image: each distorted pixel shows the pinhole pixel its undistorted ray hits
    rays = camera.rays()
    u = np.rint(RS_K[0, 0] * rays[..., 0] + RS_K[0, 2]).astype(int)
    v = np.rint(RS_K[1, 1] * rays[..., 1] + RS_K[1, 2]).astype(int)
    inside = (u >= 0) & (u < RS.width) & (v >= 0) & (v < RS.height)
    distorted = np.zeros_like(pinhole)
    distorted[inside] = pinhole[v[inside], u[inside]]
    recovered = camera.undistort_depth(distorted)
    both = (recovered > 0) & (pinhole > 0)
    assert both.mean() > 0.8
    np.testing.assert_allclose(recovered[both], pinhole[both], rtol=0.01)


def test_realsense_into_the_dslr_view_for_overlays():
    cal = calibration(dist=(-0.1, 0.02, 0.0, 0.0, 0.0))
    pose = cal.realsense_from_dslr
    view = RealSenseView(PinholeCamera(RS_K, np.zeros(5), (RS.width, RS.height)), pose)
    rs_depth = plane_depth(RS_K, (RS.width, RS.height), pose.R, pose.t).astype(np.float32)
    in_dslr = realsense_in_dslr(rs_depth, cal, view, DSLR_SIZE)
    rays = cal.dslr.scaled_to(DSLR_SIZE).rays()
    truth = OFFSET / (np.concatenate([rays, np.ones((*rays.shape[:2], 1))], -1) @ NORMAL)
    hit = in_dslr > 0
    assert hit.mean() > 0.2  # the RealSense samples the scene 2× coarser: a sparse overlay
    np.testing.assert_allclose(in_dslr[hit], truth[hit], rtol=0.01)


GOOD = POSE.calibration(PinholeCamera(DSLR_K, np.zeros(5), DSLR_SIZE))


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d.pop("dslr"), "dslr is missing"),
        (lambda d: d["realsense_color"].pop("K"), r"realsense_color.K is missing"),
        (lambda d: d.update(version=2), "unknown version 2"),
        (lambda d: d.update(units="mm"), "units must be 'm'"),
        (lambda d: d["realsense_from_dslr"].update(R=[[1, 0, 0], [0, 1, 0], [0, 0, 1.01]]), r"not a rotation \(\|R"),
        (lambda d: d["realsense_from_dslr"].update(R=[[-1, 0, 0], [0, 1, 0], [0, 0, 1]]), "not a rotation.*reflection"),
        (lambda d: d["realsense_from_dslr"].update(t=[30.0, 70.0, 0.0]), "metres expected"),
        (lambda d: d["dslr"].update(K=[[1, 0], [0, 1]]), r"dslr.K must have shape \[3, 3\]"),
        (lambda d: d["dslr"].update(dist=[0.1, 0.2, 0.3]), "dslr.dist must list"),
        (lambda d: d["dslr"].update(size=[640]), r"dslr.size must be \[width, height\]"),
        (lambda d: d["realsense_from_dslr"].pop("t"), "realsense_from_dslr must be an object"),
    ],
)
def test_bad_calibration_files_are_refused(edit, message):
    doc = copy.deepcopy(GOOD)
    edit(doc)
    with pytest.raises(CalibrationError, match=message):
        parse_calibration(doc)


def test_one_rotation_tolerance_for_calibration_and_scene():
    """A rotation written with five decimals reads in both documents; 1e-3 off, or a reflection, in neither."""
    from defocus_common.camera import ROTATION_TOLERANCE, rotation_problem
    from defocus_common.scene import SceneError, _extrinsics

    exact = np.asarray(GOOD["realsense_from_dslr"]["R"])
    rounded = np.round(exact, 5)
    assert 1e-6 < np.abs(rounded @ rounded.T - np.eye(3)).max() < ROTATION_TOLERANCE
    for r, problem in ((rounded, None), (exact * 1.001, "exceeds"), (exact @ np.diag([1, 1, -1]), "reflection")):
        doc = copy.deepcopy(GOOD)
        doc["realsense_from_dslr"]["R"] = r.tolist()
        scene_pose = {"rotation": r.tolist(), "translation_m": [0.01, 0.0, 0.0]}
        if problem is None:
            assert rotation_problem(r) is None
            np.testing.assert_array_equal(parse_calibration(doc).realsense_from_dslr.R, r)
            assert _extrinsics(scene_pose, "depth_to_color")["rotation"] == r.tolist()
        else:
            assert problem in rotation_problem(r)
            with pytest.raises(CalibrationError, match=problem):
                parse_calibration(doc)
            with pytest.raises(SceneError, match=f"depth_to_color.rotation must be a rotation.*{problem}"):
                _extrinsics(scene_pose, "depth_to_color")


def test_pose_helpers():
    pose = parse_calibration(GOOD).realsense_from_dslr
    assert pose.angle_deg == pytest.approx(np.linalg.norm([2.0, -3.0, 1.0]), rel=1e-9)
    # the RealSense centre, −Rᵀ t, is where it was mounted
    np.testing.assert_allclose(pose.inverse().t, [0.03, -0.07, 0.01], atol=1e-12)
    rng = np.random.default_rng(0)
    points = rng.normal(size=(20, 3))
    np.testing.assert_allclose(pose.inverse().apply(pose.apply(points)), points, atol=1e-12)
    other = RigidTransform.mounted((0.1, 0.0, -0.02), (0.0, 5.0, 0.0))
    np.testing.assert_allclose(pose.then(other).apply(points), other.apply(pose.apply(points)), atol=1e-12)
    np.testing.assert_allclose(RigidTransform.identity().apply(points), points)


def test_a_camera_projects_its_own_rays_back_to_its_pixels_at_any_resolution():
    camera = PinholeCamera(DSLR_K, np.array([-0.2, 0.05, 0.0, 0.001, 0.0]), DSLR_SIZE).scaled_to((96, 64))
    rays = camera.rays().reshape(-1, 2)
    pixels = camera.project(np.c_[rays * 2.5, np.full(len(rays), 2.5)])
    grid = np.stack(np.meshgrid(np.arange(96.0), np.arange(64.0)), -1).reshape(-1, 2)
    np.testing.assert_allclose(pixels, grid, atol=1e-6)


def test_the_calibration_writer_round_trips():
    from defocus_common.calibration import calibration_document

    rs = PinholeCamera.from_intrinsics(610.0, 611.0, 318.5, 241.0, (640, 480), [0.1, -0.2, 0.001, 0.002, 0.05])
    dslr = PinholeCamera(DSLR_K, np.array([0.01, 0.0, 0.0, 0.0, 0.0]), DSLR_SIZE)
    pose = RigidTransform.mounted([0.06, -0.02, 0.01], [1.0, -2.0, 0.5])
    doc = calibration_document(dslr.to_json(rms_px=0.2), rs.to_json(), pose, {"rms_px": 0.3}, source="test")
    read = json.loads(json.dumps(doc))
    cal = parse_calibration(read)
    for got, want in ((cal.dslr, dslr), (cal.realsense_color, rs)):
        np.testing.assert_array_equal(got.K, want.K)
        np.testing.assert_array_equal(got.dist, want.dist)
        assert got.size == want.size
    np.testing.assert_array_equal(cal.realsense_from_dslr.R, pose.R)
    np.testing.assert_array_equal(cal.realsense_from_dslr.t, pose.t)
    assert read["source"] == "test" and read["realsense_from_dslr"]["rms_px"] == 0.3 and read["dslr"]["rms_px"] == 0.2
