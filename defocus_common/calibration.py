"""The rig calibration file (``rig.json``, version 1): intrinsics, distortion and the DSLR→RealSense pose.

Written by ``rig-calib solve``, copied by the agent into every scene (``scene.json``'s
``calibration``), read by the server's evaluation. Units: metres, pixels; OpenCV's conventions
(pixel centres at integer coordinates, distortion ``[k1, k2, p1, p2, k3]``; R, t map a point in
DSLR camera coordinates to RealSense colour camera coordinates: X_rs = R · X_dslr + t)::

    {"version": 1, "units": "m", "created_at": "...", "board": {...},
     "dslr": {"K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], "dist": [k1, k2, p1, p2, k3], "size": [w, h],
              "rms_px": 0.21},
     "realsense_color": {"K": ..., "dist": ..., "size": [w, h], "rms_px": ...},
     "realsense_from_dslr": {"R": [[...], [...], [...]], "t": [x, y, z], "rms_px": ...}}

Extra keys (per-view residuals, the SDK's intrinsics for comparison, ...) are allowed and kept.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from defocus_common import validate
from defocus_common.camera import PinholeCamera, RigidTransform, rotation_problem
from defocus_common.documents import read_json
from defocus_common.errors import InputError

CALIBRATION_VERSION = 1


class CalibrationError(InputError):
    """A rig calibration document broke the format; the message names the key."""


@dataclass(frozen=True)
class RigCalibration:
    """Both cameras and the pose between them (X_rs = R · X_dslr + t); ``doc`` the file as read."""

    dslr: PinholeCamera
    realsense_color: PinholeCamera
    realsense_from_dslr: RigidTransform
    doc: dict[str, Any]


def _matrix(value: Any, shape: tuple[int, ...], where: str) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise CalibrationError(f"calibration: {where} must be numbers of shape {list(shape)}") from None
    if array.shape != shape:
        raise CalibrationError(f"calibration: {where} must have shape {list(shape)}, got {list(array.shape)}")
    if not np.isfinite(array).all():
        raise CalibrationError(f"calibration: {where} holds non-finite values")
    return array


def _camera(doc: dict[str, Any], key: str) -> PinholeCamera:
    cam = doc.get(key)
    if cam is None:
        raise CalibrationError(f"calibration: {key} is missing (an object with K, dist, size)")
    cam = validate.mapping(cam, f"calibration: {key}", CalibrationError)
    for field in ("K", "dist", "size"):
        validate.required(cam, field, f"calibration: {key}.", CalibrationError)
    k = _matrix(cam["K"], (3, 3), f"{key}.K")
    if k[0, 0] <= 0 or k[1, 1] <= 0 or not np.allclose(k[2], [0, 0, 1]) or k[1, 0] != 0 or k[2, 0] != 0:
        raise CalibrationError(f"calibration: {key}.K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")
    dist = np.asarray(cam["dist"], dtype=object)
    if dist.ndim != 1 or len(dist) not in (4, 5, 8, 12, 14):
        raise CalibrationError(f"calibration: {key}.dist must list 4, 5, 8, 12 or 14 coefficients (OpenCV's order)")
    dist = _matrix(cam["dist"], (len(dist),), f"{key}.dist")
    size = cam["size"]
    if not (isinstance(size, list) and len(size) == 2):
        raise CalibrationError(f"calibration: {key}.size must be [width, height] in pixels, got {size!r}")
    width, height = (validate.number(v, f"calibration: {key}.size[{i}]", CalibrationError, minimum=1, integer=True,
                                     unit="px") for i, v in enumerate(size))  # fmt: skip
    return PinholeCamera(k, dist, (width, height))


def calibration_document(
    dslr: dict[str, Any],
    realsense_color: dict[str, Any],
    realsense_from_dslr: RigidTransform,
    pose_extra: dict[str, Any] | None = None,
    **extra: Any,
) -> dict[str, Any]:
    """The calibration document (what :func:`parse_calibration` reads): both cameras as
    :meth:`PinholeCamera.to_json` gives them (with their own extra keys), the pose with ``pose_extra`` (its
    residuals), and ``extra`` top-level keys (``source``, ``board``, ``created_at``, …)."""
    pose = {
        "R": np.asarray(realsense_from_dslr.R, float).tolist(),
        "t": np.asarray(realsense_from_dslr.t, float).tolist(),
    }
    return {
        "version": CALIBRATION_VERSION,
        "units": "m",
        **extra,
        "dslr": dslr,
        "realsense_color": realsense_color,
        "realsense_from_dslr": {**pose, **(pose_extra or {})},
    }


def parse_calibration(doc: Any) -> RigCalibration:
    """Validate a decoded calibration document. Raises :class:`CalibrationError` naming the problem."""
    validate.mapping(doc, "calibration", CalibrationError)
    version = doc.get("version")
    if version != CALIBRATION_VERSION or isinstance(version, bool):
        raise CalibrationError(f"calibration: unknown version {version!r} (this reader knows {CALIBRATION_VERSION})")
    if doc.get("units", "m") != "m":
        raise CalibrationError(f"calibration: units must be 'm', got {doc.get('units')!r}")
    dslr, rs = _camera(doc, "dslr"), _camera(doc, "realsense_color")
    pose = doc.get("realsense_from_dslr")
    if not isinstance(pose, dict) or "R" not in pose or "t" not in pose:
        raise CalibrationError("calibration: realsense_from_dslr must be an object with R (3×3) and t (metres)")
    rotation = _matrix(pose["R"], (3, 3), "realsense_from_dslr.R")
    problem = rotation_problem(rotation)
    if problem is not None:
        raise CalibrationError(f"calibration: realsense_from_dslr.R is not a rotation ({problem})")
    t = _matrix(pose["t"], (3,), "realsense_from_dslr.t")
    if np.linalg.norm(t) > 10.0:
        raise CalibrationError(f"calibration: realsense_from_dslr.t is {np.linalg.norm(t):.1f} m long: metres expected")
    return RigCalibration(dslr, rs, RigidTransform(rotation, t), doc)


def read_calibration(path: str | Path) -> RigCalibration:
    """Read and validate rig-calib's ``rig.json``. Raises :class:`CalibrationError` naming the problem."""
    doc = read_json(Path(path), f"calibration file {path}", CalibrationError)
    try:
        return parse_calibration(doc)
    except CalibrationError as error:  # parse_calibration speaks of "calibration": name the file that was read
        raise CalibrationError(str(error).replace("calibration:", f"calibration file {path}:", 1)) from None
