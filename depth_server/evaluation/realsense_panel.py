"""The scene's RealSense depth as a picture beside the prediction: in the DSLR view at the prediction's size
(registered, or splatted through the rig calibration with the cracks between its pixels closed), or in its own
view where the scene has no calibration."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from defocus_common.scene import Scene
from depth_server.evaluation.alignment import realsense_in_dslr, realsense_view


@dataclass(frozen=True)
class RealSensePanel:
    """The RealSense depth for the report's panel at the prediction's size.

    Attributes:
        raw: [H, W] metres, 0 = no measurement: as registered or splatted into the DSLR view.
        shown: ``raw`` with the cracks between splatted RealSense pixels closed (the picture).
        where: how it got there, for captions.
        in_dslr_view: False when it is in the RealSense's own view (no calibration).
    """

    raw: np.ndarray
    shown: np.ndarray
    where: str
    in_dslr_view: bool


def close_cracks(depth_m: np.ndarray, footprint_px: float) -> np.ndarray:
    """Fill the gaps a coarser camera leaves when splatted into a finer one: each empty pixel takes the nearest
    surface (smallest depth) within a ``footprint_px`` square; larger empty areas stay empty."""
    k = max(1, int(np.ceil(footprint_px))) | 1
    if k == 1:
        return depth_m
    import cv2

    far = np.where(depth_m > 0, depth_m, np.inf).astype(np.float32)
    near = cv2.erode(far, np.ones((k, k), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=np.inf)
    return np.where(depth_m > 0, depth_m, np.where(np.isfinite(near), near, 0.0)).astype(np.float32)


def realsense_panel(scene: Scene, size_hw: tuple[int, int]) -> RealSensePanel | None:
    """The scene's RealSense depth in the DSLR view at ``size_hw`` (H, W), or None without RealSense depth."""
    info, rs = scene.info, scene.realsense_depth_m
    if rs is None:
        return None
    h, w = size_hw
    if info.realsense.view == "aif":
        return RealSensePanel(rs, rs, "registered to the AIF frame", True)
    if info.calibration is None:
        return RealSensePanel(rs, rs, "in its own view (no rig calibration)", False)
    calibration = info.calibration
    view = realsense_view(info, calibration, rs.shape)
    raw = realsense_in_dslr(rs, calibration, view, (w, h))
    footprint = calibration.dslr.scaled_to((w, h)).K[0, 0] / view.camera.K[0, 0]
    where = "reprojected into the DSLR view through the rig calibration"
    if footprint > 1:
        where += f", gaps between its pixels closed over {max(1, int(np.ceil(footprint))) | 1} px"
    return RealSensePanel(raw, close_cracks(raw, footprint), where, True)
