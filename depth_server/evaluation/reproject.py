"""Ground-truth alignment: predicted depth (DSLR view) against RealSense depth (its own view).

The paper's procedure: back-project the predicted depth with K_DSLR (its distortion undone) at the
working resolution, move the points by the calibrated pose into the RealSense, project them with a
z-buffer (nearest surface wins, depth along the RealSense's axis), undistort the RealSense depth with
its coefficients, and compare only where both maps have depth. The RealSense depth stays in the
depth camera's view: the pose DSLR → RealSense colour is composed with the SDK's depth → colour
extrinsics (identity where the scene has none: depth registered to the colour camera).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from defocus_common.calibration import CameraModel, RigCalibration, parse_calibration
from defocus_common.errors import InputError
from defocus_common.reproject import pinhole_matrix, pixel_rays, reproject_depth, zbuffer
from defocus_common.scene import SceneInfo


@dataclass(frozen=True)
class RealSenseView:
    """The RealSense depth camera of a scene: its model and the pose X_rs = R · X_dslr + t."""

    camera: CameraModel
    R: np.ndarray
    t: np.ndarray


def undistorted_rays(camera: CameraModel) -> np.ndarray:
    """x/z, y/z of every pixel centre of a distorted camera (OpenCV's model inverted): [h, w, 2]."""
    w, h = camera.size
    grid = np.stack(np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64)), -1).reshape(-1, 1, 2)
    if not np.any(camera.dist):
        return pixel_rays(camera.K, camera.size)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    rays = cv2.undistortPoints(grid, camera.K, camera.dist, R=None, P=None, criteria=criteria)
    return rays.reshape(h, w, 2)


def undistort_depth(depth_m: np.ndarray, camera: CameraModel) -> np.ndarray:
    """Resample a depth map of a distorted camera onto the ideal pinhole ``camera.K`` (nearest: depths of
    neighbouring surfaces are never blended)."""
    if not np.any(camera.dist):
        return np.asarray(depth_m, np.float32)
    map_x, map_y = cv2.initUndistortRectifyMap(camera.K, camera.dist, None, camera.K, camera.size, cv2.CV_32FC1)
    return cv2.remap(np.asarray(depth_m, np.float32), map_x, map_y, cv2.INTER_NEAREST, borderValue=0.0)


def realsense_view(info: SceneInfo, calibration: RigCalibration, depth_shape: tuple[int, int]) -> RealSenseView:
    """The RealSense depth camera of ``info`` (intrinsics, distortion and depth → colour extrinsics from the
    scene's validated RealSense section), posed by ``calibration``. OpenCV's model is Brown–Conrady: the
    coefficients of other SDK models are not applied (the D4xx depth streams report zeros)."""
    if info.realsense is None:
        raise InputError("the scene carries no RealSense depth")
    rs = info.realsense
    k = pinhole_matrix(rs.intrinsics["fx"], rs.intrinsics["fy"], rs.intrinsics["cx"], rs.intrinsics["cy"])
    brown = rs.distortion["model"] == "brown_conrady"
    dist = np.asarray(rs.distortion["coeffs"] if brown else [0.0] * 5, np.float64)
    r_cd, t_cd = np.eye(3), np.zeros(3)  # X_color = r_cd · X_depth + t_cd
    if rs.depth_to_color is not None:
        r_cd = np.asarray(rs.depth_to_color["rotation"], np.float64)
        t_cd = np.asarray(rs.depth_to_color["translation_m"], np.float64)
    rotation = r_cd.T @ calibration.R
    translation = r_cd.T @ (calibration.t - t_cd)
    h, w = depth_shape
    return RealSenseView(CameraModel(k, dist, (w, h)), rotation, translation)


def prediction_in_realsense(pred_m: np.ndarray, calibration: RigCalibration, view: RealSenseView) -> np.ndarray:
    """Predicted depth [H, W] (DSLR working view) as the RealSense would see it: [h, w], 0 = no point."""
    h, w = np.shape(pred_m)
    dslr = calibration.dslr.scaled_to((w, h))
    return reproject_depth(pred_m, undistorted_rays(dslr), view.R, view.t, view.camera.K, view.camera.size)


def realsense_in_dslr(
    rs_depth_m: np.ndarray, calibration: RigCalibration, view: RealSenseView, size: tuple[int, int]
) -> np.ndarray:
    """The opposite direction, for overlays: RealSense depth splatted into the DSLR view at ``size``
    (distortion included), depth along the DSLR's axis."""
    depth = undistort_depth(rs_depth_m, view.camera)
    d = np.asarray(depth, np.float64)
    valid = d > 0
    rays = pixel_rays(view.camera.K, view.camera.size)[valid]
    xyz_rs = np.concatenate([rays * d[valid][:, None], d[valid][:, None]], axis=1)
    xyz = (xyz_rs - view.t) @ view.R  # X_dslr = Rᵀ (X_rs − t)
    dslr = calibration.dslr.scaled_to(size)
    front = xyz[:, 2] > 1e-6
    pixels, _ = cv2.projectPoints(xyz[front], np.zeros(3), np.zeros(3), dslr.K, dslr.dist)
    pixels = pixels.reshape(-1, 2)
    return zbuffer(pixels[:, 0], pixels[:, 1], xyz[front, 2], size)


@dataclass(frozen=True)
class AlignedDepth:
    """Prediction and reference in one view (``view``: "aif" or "realsense")."""

    pred_m: np.ndarray
    reference_m: np.ndarray
    view: str


def align_for_metrics(pred_m: np.ndarray, info: SceneInfo, rs_depth_m: np.ndarray) -> AlignedDepth | None:
    """Bring prediction and RealSense depth into one view, or None when the scene cannot be scored
    (RealSense depth in its own view without a calibration)."""
    if info.realsense is None:
        return None
    if info.realsense.view == "aif":
        return AlignedDepth(np.asarray(pred_m), np.asarray(rs_depth_m), "aif")
    if info.calibration is None:
        return None
    calibration = parse_calibration(info.calibration)
    view = realsense_view(info, calibration, np.shape(rs_depth_m))
    return AlignedDepth(
        prediction_in_realsense(pred_m, calibration, view), undistort_depth(rs_depth_m, view.camera), "realsense"
    )
