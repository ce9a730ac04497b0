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
HELD_OUT_MIN_VIEWS = 8
"""With at least this many views both cameras saw, a quarter of them is held out of a first fit to check it."""
ROTATION_GOAL_DEG = 0.08
"""The pose's rotation uncertainty a calibration should reach; above it the report asks for more views."""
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


@dataclass(frozen=True)
class HeldOutCheck:
    """How far the calibrated pose is from what each held-out view says on its own: per view, the board's pose
    in each camera by PnP (the calibrated intrinsics) gives a DSLR→RealSense transform; its rotation angle from
    the calibrated one (degrees) and the distance between the translations (metres). Medians over the views."""

    rotation_deg: float
    translation_m: float
    per_view: dict[str, tuple[float, float]]
    fitted_views: int

    def to_json(self) -> dict[str, Any]:
        return {
            "views": sorted(self.per_view),
            "fitted_views": self.fitted_views,
            "median_rotation_deg": self.rotation_deg,
            "median_translation_m": self.translation_m,
        }


@dataclass(frozen=True)
class PoseSpread:
    """How much the pose moves when the views are resampled (a bootstrap: ``samples`` refits, each on as many
    views drawn with replacement): the RMS rotation angle (degrees) and translation distance (metres) of the
    refits from the pose. It follows the pose's error where held-out views cannot: both cameras' intrinsics are
    refitted with it, so a rotation traded against the RealSense's principal point shows."""

    rotation_deg: float
    translation_m: float
    samples: int

    def to_json(self) -> dict[str, Any]:
        return {"rotation_deg": self.rotation_deg, "translation_m": self.translation_m, "samples": self.samples}


def _board_pose(view: Detection, camera: CameraResult) -> RigidTransform:
    _, r, t = cv2.solvePnP(view.object_points, view.image_points, camera.K, camera.dist)
    r, t = cv2.solvePnPRefineLM(view.object_points, view.image_points, camera.K, camera.dist, r, t)
    return RigidTransform(cv2.Rodrigues(r)[0], t.reshape(3))


def held_out_check(
    dslr_views: dict[str, Detection], rs_views: dict[str, Detection], dslr: CameraResult, rs: CameraResult,
    pose: PoseResult,
) -> HeldOutCheck:  # fmt: skip
    """:class:`HeldOutCheck` of ``pose`` on views both cameras saw that the fit did not use."""
    per_view = {}
    for name in sorted(set(dslr_views) & set(rs_views)):
        seen = _board_pose(dslr_views[name], dslr).inverse().then(_board_pose(rs_views[name], rs))
        apart = pose.realsense_from_dslr.inverse().then(seen)
        per_view[name] = (apart.angle_deg, float(np.linalg.norm(seen.t - pose.realsense_from_dslr.t)))
    if not per_view:
        raise CalibrationFailed("no held-out view shows the board to both cameras")
    angles, distances = zip(*per_view.values(), strict=True)
    return HeldOutCheck(float(np.median(angles)), float(np.median(distances)), per_view, len(pose.per_view_rms_px))


def pose_spread(
    dslr_views: dict[str, Detection], rs_views: dict[str, Detection], pose: PoseResult, samples: int = 24,
    seed: int = 0,
) -> PoseSpread:  # fmt: skip
    """:class:`PoseSpread` of ``pose`` over ``samples`` refits on views drawn with replacement (seeded: the same
    views give the same figure)."""
    common = sorted(set(dslr_views) & set(rs_views))
    rng = np.random.default_rng(seed)
    angles, distances = [], []
    for _ in range(samples):
        drawn = rng.choice(len(common), len(common), replace=True)
        names = {f"{common[i]}#{k}": common[i] for k, i in enumerate(drawn)}
        dslr_set = {key: dslr_views[name] for key, name in names.items()}
        rs_set = {key: rs_views[name] for key, name in names.items()}
        try:
            dslr, rs = calibrate_camera(dslr_set, "DSLR"), calibrate_camera(rs_set, "RealSense colour")
            refit, _, _ = calibrate_pose(dslr_set, rs_set, dslr, rs)
        except (CalibrationFailed, cv2.error):
            continue  # a draw too narrow to fit: the others tell the spread
        apart = pose.realsense_from_dslr.inverse().then(refit.realsense_from_dslr)
        angles.append(apart.angle_deg)
        distances.append(float(np.linalg.norm(refit.realsense_from_dslr.t - pose.realsense_from_dslr.t)))
    if not angles:
        raise CalibrationFailed("no resampling of the views could be fitted: the views are too few or too alike")
    rms = lambda values: float(np.sqrt(np.mean(np.square(values))))  # noqa: E731
    return PoseSpread(rms(angles), rms(distances), len(angles))


def check_on_held_out_views(
    dslr_views: dict[str, Detection], rs_views: dict[str, Detection]
) -> HeldOutCheck | None:  # fmt: skip
    """Fit both cameras and the pose without every fourth view both cameras saw, and :func:`held_out_check` it on
    those; None with fewer than HELD_OUT_MIN_VIEWS such views (too few to spare a quarter)."""
    common = sorted(set(dslr_views) & set(rs_views))
    if len(common) < HELD_OUT_MIN_VIEWS:
        return None
    held = set(common[::4])
    fit_dslr = {n: v for n, v in dslr_views.items() if n not in held}
    fit_rs = {n: v for n, v in rs_views.items() if n not in held}
    dslr, rs = calibrate_camera(fit_dslr, "DSLR"), calibrate_camera(fit_rs, "RealSense colour")
    pose, dslr, rs = calibrate_pose(fit_dslr, fit_rs, dslr, rs)
    return held_out_check({n: dslr_views[n] for n in held}, {n: rs_views[n] for n in held}, dslr, rs, pose)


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


def _check_lines(check: HeldOutCheck | None, spread: PoseSpread) -> list[str]:
    """What the report says of the pose's own checks, with a warning where its rotation is not pinned."""
    lines = [
        f"pose spread over {spread.samples} refits on resampled views: {spread.rotation_deg:.3f}° and "
        f"{1000 * spread.translation_m:.2f} mm (RMS)"
    ]
    if check is None:
        lines.append(f"pose not checked on held-out views: fewer than {HELD_OUT_MIN_VIEWS} views show the board to "
                     "both cameras (shoot 15–25)")  # fmt: skip
    else:
        lines.append(
            f"pose checked on {len(check.per_view)} views left out of a fit on the other {check.fitted_views}: each "
            f"disagrees by {check.rotation_deg:.3f}° and {1000 * check.translation_m:.2f} mm (median)"
        )
    if spread.rotation_deg > ROTATION_GOAL_DEG:
        lines.append(
            f"warning: the pose's rotation moves by more than {ROTATION_GOAL_DEG}° between refits: add views (the "
            "RealSense's corners are the noisy ones: fill its frame, tilt the board up to 40°, or calibrate its "
            "colour stream at 1280×720 or more)"
        )
    return lines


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
    check = check_on_held_out_views(dslr_views, rs_views)
    spread = pose_spread(dslr_views, rs_views, pose)
    for what, cam in (("DSLR", dslr), ("RealSense colour", rs)):
        report.append(f"{what}: {len(cam.per_view_rms_px)} views, RMS {cam.rms_px:.3f} px, fx {cam.K[0, 0]:.2f} px")
        report.extend(f"{what}: view {n} is an outlier (RMS {cam.per_view_rms_px[n]:.2f} px)" for n in cam.outliers)
    report.append(
        f"pose: {len(pose.per_view_rms_px)} common views, RMS {pose.rms_px:.3f} px, "
        f"baseline {np.linalg.norm(pose.realsense_from_dslr.t) * 1000:.1f} mm"
    )
    report.extend(_check_lines(check, spread))
    rs_extra = {} if sdk_color is None else {"compared_with_sdk": _sdk_comparison(sdk_color, rs)}
    if sdk_color is not None:
        diff = rs_extra["compared_with_sdk"]["fx_difference"]
        report.append(f"RealSense colour fx differs from the SDK's by {100 * diff:+.2f} %")
    doc = calibration_document(
        dslr.to_json(),
        rs.to_json(**rs_extra),
        pose.realsense_from_dslr,
        {
            "rms_px": pose.rms_px,
            "per_view_rms_px": pose.per_view_rms_px,
            **({} if check is None else {"held_out": check.to_json()}),
            "spread": spread.to_json(),
        },
        created_at=datetime.now(timezone.utc).isoformat(timespec="seconds"),
        board=spec.to_json(),
        rejected_views={
            **{f"dslr/{k}": v for k, v in dslr_rejected.items()},
            **{f"realsense/{k}": v for k, v in rs_rejected.items()},
        },
    )
    parse_calibration(doc)  # what we write, we can read
    return doc, report
