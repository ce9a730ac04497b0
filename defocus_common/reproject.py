"""Depth maps from one pinhole camera to another: back-project, transform, z-buffered splat.

Pure numpy, so that the simulator (agent side) and the server's evaluation use the same projection.
Depth is along each camera's optical axis (z), metres; 0 = no depth.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from defocus_common.errors import InputError


def pixel_rays(k: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Rays (x/z, y/z) of every pixel centre of a pinhole camera ``k`` at ``size`` (w, h): [h, w, 2]."""
    w, h = size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    y = (v - k[1, 2]) / k[1, 1]
    x = (u - k[0, 2] - k[0, 1] * y) / k[0, 0]
    return np.stack([x, y], axis=-1)


SPLAT_CHUNK = 1 << 18
"""Points a reprojection moves and splats at a time: its float64 temporaries stay near 20 MB a chunk
instead of growing with the frame (a 2808×1872 prediction is 5.3 M points)."""


class DepthSplat:
    """A z-buffer of a [h, w] map at ``size`` (w, h) that takes its points a chunk at a time: each lands
    on its nearest pixel, and where several land on one pixel the smallest z wins."""

    def __init__(self, size: tuple[int, int]) -> None:
        self.size = size
        self._buffer = np.full(size[1] * size[0], np.inf)

    def add(self, u: np.ndarray, v: np.ndarray, z: np.ndarray) -> DepthSplat:
        """Splat depths ``z`` at image positions (u, v) (pixels, any float); out-of-frame, non-finite and
        non-positive ones are skipped."""
        w, h = self.size
        iu, iv = np.rint(u).astype(np.int64), np.rint(v).astype(np.int64)
        inside = (iu >= 0) & (iu < w) & (iv >= 0) & (iv < h) & np.isfinite(z) & (z > 0)
        np.minimum.at(self._buffer, iv[inside] * w + iu[inside], z[inside])
        return self

    def add_points(self, points: np.ndarray, k: np.ndarray, *, min_depth_m: float = 1e-6) -> DepthSplat:
        """Project 3-D points [N, 3] (this map's camera coordinates) with the pinhole ``k`` and splat them;
        points nearer than ``min_depth_m`` or non-finite are skipped."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        pts = pts[np.isfinite(pts).all(axis=1) & (pts[:, 2] > min_depth_m)]
        x, y, z = pts[:, 0] / pts[:, 2], pts[:, 1] / pts[:, 2], pts[:, 2]
        return self.add(k[0, 0] * x + k[0, 1] * y + k[0, 2], k[1, 1] * y + k[1, 2], z)

    def depth(self) -> np.ndarray:
        """The map [h, w] float32, metres; 0 where no point landed."""
        w, h = self.size
        return np.where(np.isfinite(self._buffer), self._buffer, 0.0).reshape(h, w).astype(np.float32)


def point_chunks(depth_m: np.ndarray, rays: np.ndarray) -> Iterator[np.ndarray]:
    """The valid pixels (finite, > 0) of a depth map [h, w] with its rays [h, w, 2] (x/z, y/z) as 3-D
    points in that camera's coordinates, [n, 3] float64, :data:`SPLAT_CHUNK` at a time."""
    d = np.asarray(depth_m).reshape(-1)
    flat_rays = np.asarray(rays).reshape(-1, 2)
    index = np.flatnonzero(np.isfinite(d) & (d > 0))
    for start in range(0, len(index), SPLAT_CHUNK):
        i = index[start : start + SPLAT_CHUNK]
        z = d[i].astype(np.float64)
        yield np.concatenate([flat_rays[i] * z[:, None], z[:, None]], axis=1)


def reproject_depth(
    depth_m: np.ndarray,
    rays: np.ndarray,
    rotation: np.ndarray,
    translation_m: np.ndarray,
    k_target: np.ndarray,
    size_target: tuple[int, int],
) -> np.ndarray:
    """Depth [h, w] seen by a source camera with per-pixel ``rays`` [h, w, 2] (undistorted x/z, y/z),
    moved by X_t = R · X_s + t into a pinhole target camera: its depth map [H_t, W_t] (z-buffered)."""
    if rays.shape[:2] != np.shape(depth_m):
        raise InputError(f"rays {list(rays.shape[:2])} and depth {list(np.shape(depth_m))} must cover the same pixels")
    r, t, k = np.asarray(rotation, np.float64), np.asarray(translation_m, np.float64), np.asarray(k_target, np.float64)
    splat = DepthSplat(size_target)
    for xyz in point_chunks(depth_m, rays):
        splat.add_points(xyz @ r.T + t, k)
    return splat.depth()
