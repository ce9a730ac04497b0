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

import numpy as np

from defocus_common.calibration import RigCalibration
from defocus_common.camera import PinholeCamera, RigidTransform
from defocus_common.errors import InputError
from defocus_common.reproject import DepthSplat, pixel_rays, point_chunks, reproject_depth
from defocus_common.scene import SceneInfo


@dataclass(frozen=True)
class RealSenseView:
    """The RealSense depth camera of a scene and its pose on the rig (X_rs_depth = R · X_dslr + t)."""

    camera: PinholeCamera
    from_dslr: RigidTransform


def realsense_view(info: SceneInfo, calibration: RigCalibration, depth_shape: tuple[int, int]) -> RealSenseView:
    """The RealSense depth camera of ``info`` (intrinsics, distortion and depth → colour extrinsics from the
    scene's validated RealSense section, :meth:`~defocus_common.scene.RealSenseInfo.camera`), posed by
    ``calibration``."""
    if info.realsense is None:
        raise InputError("the scene carries no RealSense depth")
    h, w = depth_shape
    camera = info.realsense.camera((w, h))
    return RealSenseView(camera, calibration.realsense_from_dslr.then(info.realsense.color_from_depth().inverse()))


def prediction_in_realsense(pred_m: np.ndarray, calibration: RigCalibration, view: RealSenseView) -> np.ndarray:
    """Predicted depth [H, W] (DSLR working view) as the RealSense would see it: [h, w], 0 = no point."""
    h, w = np.shape(pred_m)
    dslr = calibration.dslr.scaled_to((w, h))
    pose = view.from_dslr
    return reproject_depth(pred_m, dslr.rays(), pose.R, pose.t, view.camera.K, view.camera.size)


def realsense_in_dslr(
    rs_depth_m: np.ndarray, calibration: RigCalibration, view: RealSenseView, size: tuple[int, int]
) -> np.ndarray:
    """The opposite direction, for overlays: RealSense depth splatted into the DSLR view at ``size``
    (distortion included), depth along the DSLR's axis."""
    d = view.camera.undistort_depth(rs_depth_m)
    rays = pixel_rays(view.camera.K, view.camera.size)  # the depth map is on the ideal pinhole now
    to_dslr = view.from_dslr.inverse()
    dslr = calibration.dslr.scaled_to(size)
    splat = DepthSplat(size)
    for xyz in point_chunks(d, rays):
        xyz = to_dslr.apply(xyz)
        xyz = xyz[xyz[:, 2] > 1e-6]
        pixels = dslr.project(xyz)
        splat.add(pixels[:, 0], pixels[:, 1], xyz[:, 2])
    return splat.depth()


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
    calibration = info.calibration
    view = realsense_view(info, calibration, np.shape(rs_depth_m))
    return AlignedDepth(
        prediction_in_realsense(pred_m, calibration, view), view.camera.undistort_depth(rs_depth_m), "realsense"
    )
