"""Intrinsics of each camera, and the DSLR → RealSense colour pose, from ChArUco views (OpenCV)."""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from calib.board import BoardSpec
from calib.detect import MIN_CORNERS, Detection, detect_folder
from defocus_common.calibration import calibration_document, parse_calibration
from defocus_common.camera import PinholeCamera, RigidTransform
from defocus_common.errors import InputError

MIN_VIEWS = 4
OUTLIER_FACTOR = 3.0
OUTLIER_FLOOR_PX = 0.5
CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)


class CalibrationFailed(InputError):
    """Too few usable views, or no view both cameras saw; the message says which and why."""


@dataclass
class CameraResult:
    """One camera's calibration: ``K`` 3×3, ``dist`` [k1, k2, p1, p2, k3], at ``size``; reprojection
    RMS overall and per view (pixels), views flagged as outliers (RMS > 3 × median and > 0.5 px)."""

    K: np.ndarray
    dist: np.ndarray
    size: tuple[int, int]
    rms_px: float
    per_view_rms_px: dict[str, float]
    outliers: list[str] = field(default_factory=list)

    def to_json(self, **extra: Any) -> dict[str, Any]:
        return PinholeCamera(self.K, self.dist, self.size).to_json(
            rms_px=self.rms_px, per_view_rms_px=self.per_view_rms_px, outliers=self.outliers, **extra
        )


@dataclass
class PoseResult:
    """``realsense_from_dslr`` (X_rs = R · X_dslr + t, metres), from the views both cameras saw; RMS in the
    RealSense, pixels."""

    realsense_from_dslr: RigidTransform
    rms_px: float
    per_view_rms_px: dict[str, float]


def _rms(errors: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(errors.reshape(-1, 2) ** 2, axis=1))))


def calibrate_camera(detections: dict[str, Detection], what: str) -> CameraResult:
    """Intrinsics and distortion (k1, k2, p1, p2; k3 fixed at 0) from the views of one camera."""
    if len(detections) < MIN_VIEWS:
        raise CalibrationFailed(
            f"{what}: {len(detections)} usable views, at least {MIN_VIEWS} needed (10–15 from varied angles is good)"
        )
    names = sorted(detections)
    size = detections[names[0]].size
    objects = [detections[n].object_points for n in names]
    images = [detections[n].image_points for n in names]
    _, k, dist, rvecs, tvecs = cv2.calibrateCamera(objects, images, size, None, None, flags=cv2.CALIB_FIX_K3,
                                                   criteria=CRITERIA)  # fmt: skip
    per_view, squared, count = {}, 0.0, 0
    for name, obj, img, r, t in zip(names, objects, images, rvecs, tvecs, strict=True):
        projected, _ = cv2.projectPoints(obj, r, t, k, dist)
        errors = projected.reshape(-1, 2) - img
        per_view[name] = _rms(errors)
        squared += float(np.sum(errors**2))
        count += len(img)
    median = float(np.median(list(per_view.values())))
    outliers = [n for n, e in per_view.items() if e > OUTLIER_FACTOR * median and e > OUTLIER_FLOOR_PX]
    return CameraResult(k, dist.reshape(-1)[:5], size, float(np.sqrt(squared / count)), per_view, outliers)


def _views_rms(detections: dict[str, Detection], names: list[str], k: np.ndarray, dist: np.ndarray):
    """(overall RMS, per-view RMS) of ``names``' corners under the intrinsics ``k``, ``dist`` (each view's pose by
    PnP): the statistics of a camera after its intrinsics were refined jointly with the other camera."""
    per_view, squared, count = {}, 0.0, 0
    for name in names:
        view = detections[name]
        _, r, t = cv2.solvePnP(view.object_points, view.image_points, k, dist)
        r, t = cv2.solvePnPRefineLM(view.object_points, view.image_points, k, dist, r, t)
        projected, _ = cv2.projectPoints(view.object_points, r, t, k, dist)
        errors = projected.reshape(-1, 2) - view.image_points.reshape(-1, 2)
        per_view[name] = _rms(errors)
        squared += float(np.sum(errors**2))
        count += len(errors)
    return float(np.sqrt(squared / count)), per_view


def calibrate_pose(
    dslr_views: dict[str, Detection], rs_views: dict[str, Detection], dslr: CameraResult, rs: CameraResult,
    *, refine_intrinsics: bool = True,
) -> tuple[PoseResult, CameraResult, CameraResult]:  # fmt: skip
    """The rigid transform between the cameras by stereo calibration on the corner ids both saw per view: first
    with each camera's own intrinsics fixed, then refining both cameras' intrinsics and the pose jointly (one
    bundle adjustment over both cameras' corners, which pins the pose far better than fixed intrinsics do).
    Returns the pose and both cameras as refined (``refine_intrinsics=False`` stops after the first step)."""
    objects, dslr_points, rs_points, names = [], [], [], []
    for name in sorted(set(dslr_views) & set(rs_views)):
        a, b = dslr_views[name], rs_views[name]
        common, ia, ib = np.intersect1d(a.ids, b.ids, return_indices=True)
        if len(common) < MIN_CORNERS:
            continue
        objects.append(a.object_points[ia])
        dslr_points.append(a.image_points[ia])
        rs_points.append(b.image_points[ib])
        names.append(name)
    if len(names) < 3:
        raise CalibrationFailed(
            f"only {len(names)} views show at least {MIN_CORNERS} corners to both cameras (same file stem in "
            "both folders); at least 3 are needed for the DSLR→RealSense pose"
        )
    rms, k_a, dist_a, k_b, dist_b, rotation, translation, _, _ = cv2.stereoCalibrate(
        objects, dslr_points, rs_points, dslr.K, dslr.dist, rs.K, rs.dist, dslr.size,
        flags=cv2.CALIB_FIX_INTRINSIC, criteria=CRITERIA,
    )  # fmt: skip
    if refine_intrinsics and len(names) >= MIN_VIEWS:
        joint = cv2.stereoCalibrate(
            objects, dslr_points, rs_points, k_a.copy(), dist_a.copy(), k_b.copy(), dist_b.copy(), dslr.size,
            flags=cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_K3, criteria=CRITERIA,
        )  # fmt: skip
        if np.isfinite(joint[0]) and joint[0] <= rms * 1.05:  # a joint fit that did not converge is not used
            rms, k_a, dist_a, k_b, dist_b, rotation, translation = joint[:7]
            dslr, rs = (
                _refined(cam, views, k, d)
                for cam, views, k, d in ((dslr, dslr_views, k_a, dist_a), (rs, rs_views, k_b, dist_b))
            )
    per_view = {}
    for name, obj, img_a, img_b in zip(names, objects, dslr_points, rs_points, strict=True):
        _, r, t = cv2.solvePnP(obj, img_a, dslr.K, dslr.dist)
        r_board = rotation @ cv2.Rodrigues(r)[0]
        projected, _ = cv2.projectPoints(obj, cv2.Rodrigues(r_board)[0], rotation @ t + translation, rs.K, rs.dist)
        per_view[name] = _rms(projected.reshape(-1, 2) - img_b)
    return PoseResult(RigidTransform(rotation, translation.reshape(3)), float(rms), per_view), dslr, rs


def _refined(camera: CameraResult, detections: dict[str, Detection], k: np.ndarray, dist: np.ndarray) -> CameraResult:
    dist = dist.reshape(-1)[:5]
    rms, per_view = _views_rms(detections, sorted(camera.per_view_rms_px), k, dist)
    median = float(np.median(list(per_view.values())))
    outliers = [n for n, e in per_view.items() if e > OUTLIER_FACTOR * median and e > OUTLIER_FLOOR_PX]
    return CameraResult(k, dist, camera.size, rms, per_view, outliers)


def _sdk_comparison(sdk: dict[str, Any], rs: CameraResult) -> dict[str, Any]:
    """The RealSense colour intrinsics the SDK reports, beside the ones the views gave."""
    scale = rs.size[0] / sdk["width"]
    fx, fy = sdk["fx"] * scale, sdk["fy"] * scale
    return {
        "sdk": sdk,
        "fx_difference": float(rs.K[0, 0] / fx - 1.0),
        "fy_difference": float(rs.K[1, 1] / fy - 1.0),
        "principal_point_difference_px": float(
            np.hypot(rs.K[0, 2] - ((sdk["cx"] + 0.5) * scale - 0.5), rs.K[1, 2] - ((sdk["cy"] + 0.5) * scale - 0.5))
        ),
    }


def solve_rig(
    spec: BoardSpec, dslr_dir: Path, realsense_dir: Path, sdk_color: dict[str, Any] | None = None
) -> tuple[dict[str, Any], list[str]]:
    """The rig calibration document from paired view folders (same file stems), and report lines."""
    dslr_views, dslr_rejected = detect_folder(spec, dslr_dir)
    rs_views, rs_rejected = detect_folder(spec, realsense_dir)
    report = [f"rejected view {reason}" for reason in {**dslr_rejected, **rs_rejected}.values()]
    dslr = calibrate_camera(dslr_views, "DSLR")
    rs = calibrate_camera(rs_views, "RealSense colour")
    pose, dslr, rs = calibrate_pose(dslr_views, rs_views, dslr, rs)
    for what, cam in (("DSLR", dslr), ("RealSense colour", rs)):
        report.append(f"{what}: {len(cam.per_view_rms_px)} views, RMS {cam.rms_px:.3f} px, fx {cam.K[0, 0]:.2f} px")
        report.extend(f"{what}: view {n} is an outlier (RMS {cam.per_view_rms_px[n]:.2f} px)" for n in cam.outliers)
    report.append(
        f"pose: {len(pose.per_view_rms_px)} common views, RMS {pose.rms_px:.3f} px, "
        f"baseline {np.linalg.norm(pose.realsense_from_dslr.t) * 1000:.1f} mm"
    )
    rs_extra = {} if sdk_color is None else {"compared_with_sdk": _sdk_comparison(sdk_color, rs)}
    if sdk_color is not None:
        diff = rs_extra["compared_with_sdk"]["fx_difference"]
        report.append(f"RealSense colour fx differs from the SDK's by {100 * diff:+.2f} %")
    doc = calibration_document(
        dslr.to_json(),
        rs.to_json(**rs_extra),
        pose.realsense_from_dslr,
        {"rms_px": pose.rms_px, "per_view_rms_px": pose.per_view_rms_px},
        created_at=datetime.now(timezone.utc).isoformat(timespec="seconds"),
        board=spec.to_json(),
        rejected_views={
            **{f"dslr/{k}": v for k, v in dslr_rejected.items()},
            **{f"realsense/{k}": v for k, v in rs_rejected.items()},
        },
    )
    parse_calibration(doc)  # what we write, we can read
    return doc, report
