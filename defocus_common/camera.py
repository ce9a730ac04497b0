"""One camera model and one rigid transform for every side: the agent, the calibration, the simulator and the
evaluation. Pixels: (0, 0) is the centre of the top-left pixel; lengths in metres; camera coordinates x right,
y down, z forward.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from defocus_common.reproject import pixel_rays

_UNDISTORT = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)


def pinhole_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """The 3×3 intrinsic matrix K of a pinhole camera (pixels; no skew)."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class PinholeCamera:
    """Intrinsics ``K`` (3×3), OpenCV distortion ``dist`` (k1, k2, p1, p2[, k3, …]) at image ``size`` (w, h)."""

    K: np.ndarray
    dist: np.ndarray
    size: tuple[int, int]

    @classmethod
    def from_intrinsics(
        cls, fx: float, fy: float, cx: float, cy: float, size: tuple[int, int], dist: Any = None
    ) -> PinholeCamera:
        coeffs = np.zeros(5) if dist is None else np.asarray(dist, np.float64).ravel()
        return cls(pinhole_matrix(fx, fy, cx, cy), coeffs, (int(size[0]), int(size[1])))

    @property
    def distorted(self) -> bool:
        return bool(np.any(self.dist))

    def scaled_to(self, size: tuple[int, int]) -> PinholeCamera:
        """The same camera imaged at another resolution (a resampled image): x' = (x + ½) · s − ½."""
        sx, sy = size[0] / self.size[0], size[1] / self.size[1]
        k = np.asarray(self.K, np.float64).copy()
        k[0, 0], k[0, 1], k[0, 2] = k[0, 0] * sx, k[0, 1] * sx, (k[0, 2] + 0.5) * sx - 0.5
        k[1, 1], k[1, 2] = k[1, 1] * sy, (k[1, 2] + 0.5) * sy - 0.5
        return PinholeCamera(k, np.asarray(self.dist).copy(), (int(size[0]), int(size[1])))

    def rays(self) -> np.ndarray:
        """x/z, y/z of every pixel centre, the distortion undone (OpenCV's model inverted): [h, w, 2]."""
        if not self.distorted:
            return pixel_rays(self.K, self.size)
        w, h = self.size
        grid = np.stack(np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64)), -1)
        rays = cv2.undistortPoints(grid.reshape(-1, 1, 2), self.K, self.dist, R=None, P=None, criteria=_UNDISTORT)
        return rays.reshape(h, w, 2)

    def project(self, points: np.ndarray) -> np.ndarray:
        """Pixels [N, 2] of points [N, 3] in this camera's coordinates (z > 0), distortion applied."""
        pts = np.asarray(points, np.float64).reshape(-1, 3)
        if len(pts) == 0:
            return np.zeros((0, 2))
        pixels, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), self.K, self.dist)
        return pixels.reshape(-1, 2)

    def undistort_depth(self, depth_m: np.ndarray) -> np.ndarray:
        """A depth map of this (distorted) camera resampled onto its ideal pinhole K (nearest: depths of
        neighbouring surfaces are never blended)."""
        if not self.distorted:
            return np.asarray(depth_m, np.float32)
        map_x, map_y = cv2.initUndistortRectifyMap(self.K, self.dist, None, self.K, self.size, cv2.CV_32FC1)
        return cv2.remap(np.asarray(depth_m, np.float32), map_x, map_y, cv2.INTER_NEAREST, borderValue=0.0)

    def to_json(self, **extra: Any) -> dict[str, Any]:
        """The camera as the calibration file writes it (``K``, ``dist``, ``size``) plus ``extra``."""
        return {"K": np.asarray(self.K, float).tolist(), "dist": np.asarray(self.dist, float).ravel().tolist(),
                "size": [int(self.size[0]), int(self.size[1])], **extra}  # fmt: skip


@dataclass(frozen=True)
class RigidTransform:
    """X_to = R · X_from + t (metres): a pose between two cameras."""

    R: np.ndarray
    t: np.ndarray

    @classmethod
    def identity(cls) -> RigidTransform:
        return cls(np.eye(3), np.zeros(3))

    @classmethod
    def mounted(cls, position_m: Any, rotation_deg: Any) -> RigidTransform:
        """The transform into a camera whose centre is at ``position_m`` in the from-frame, turned by the
        rotation vector ``rotation_deg`` (axis × angle, degrees): X_to = R · (X_from − position)."""
        r, _ = cv2.Rodrigues(np.radians(np.asarray(rotation_deg, np.float64)).reshape(3, 1))
        return cls(r, -r @ np.asarray(position_m, np.float64))

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Points [N, 3] in the from-frame, moved into the to-frame."""
        return np.asarray(points, np.float64).reshape(-1, 3) @ np.asarray(self.R).T + np.asarray(self.t)

    def inverse(self) -> RigidTransform:
        r = np.asarray(self.R, np.float64)
        return RigidTransform(r.T, -r.T @ np.asarray(self.t, np.float64))

    def then(self, other: RigidTransform) -> RigidTransform:
        """This transform followed by ``other``: X → other(self(X))."""
        return RigidTransform(np.asarray(other.R) @ self.R, np.asarray(other.R) @ self.t + other.t)

    @property
    def angle_deg(self) -> float:
        return rotation_angle_deg(self.R)

    def to_json(self) -> dict[str, Any]:
        """``{rotation (3×3 rows), translation_m}``: the scene's and the SDK record's layout."""
        return {"rotation": np.asarray(self.R, float).tolist(), "translation_m": np.asarray(self.t, float).tolist()}


ROTATION_TOLERANCE = 1e-4
"""Largest |R Rᵀ − I| of a rotation matrix: one written in float32 (the RealSense SDK's) or with five decimals."""


def rotation_problem(r: Any) -> str | None:
    """Why the 3×3 matrix ``r`` is not a rotation (|R Rᵀ − I| over :data:`ROTATION_TOLERANCE`, or a
    reflection), or None if it is one."""
    r = np.asarray(r, np.float64)
    error = float(np.abs(r @ r.T - np.eye(3)).max())
    if error > ROTATION_TOLERANCE:
        return f"|R Rᵀ − I| = {error:.2g} exceeds {ROTATION_TOLERANCE:g}"
    if np.linalg.det(r) < 0:
        return f"determinant {np.linalg.det(r):.3f}: a reflection"
    return None


def rotation_angle_deg(r: np.ndarray) -> float:
    """The angle of a rotation matrix, degrees."""
    return math.degrees(math.acos(float(np.clip((np.trace(np.asarray(r)) - 1.0) / 2.0, -1.0, 1.0))))
