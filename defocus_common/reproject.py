"""Depth maps from one pinhole camera to another: back-project, transform, z-buffered splat.

Pure numpy, so that the simulator (agent side) and the server's evaluation use the same projection.
Depth is along each camera's optical axis (z), metres; 0 = no depth.
"""

from __future__ import annotations

import numpy as np

from defocus_common.errors import InputError


def pixel_rays(k: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Rays (x/z, y/z) of every pixel centre of a pinhole camera ``k`` at ``size`` (w, h): [h, w, 2]."""
    w, h = size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    y = (v - k[1, 2]) / k[1, 1]
    x = (u - k[0, 2] - k[0, 1] * y) / k[0, 0]
    return np.stack([x, y], axis=-1)


def zbuffer(u: np.ndarray, v: np.ndarray, z: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Splat depths ``z`` at image positions (u, v) (pixels, any float) into a [h, w] map: each lands on
    its nearest pixel, and where several land on one pixel the smallest z wins. 0 where none landed."""
    w, h = size
    iu, iv = np.rint(u).astype(np.int64), np.rint(v).astype(np.int64)
    inside = (iu >= 0) & (iu < w) & (iv >= 0) & (iv < h) & np.isfinite(z) & (z > 0)
    buffer = np.full(h * w, np.inf)
    np.minimum.at(buffer, iv[inside] * w + iu[inside], z[inside])
    buffer[~np.isfinite(buffer)] = 0.0
    return buffer.reshape(h, w).astype(np.float32)


def splat_depth(points: np.ndarray, k: np.ndarray, size: tuple[int, int], *, min_depth_m: float = 1e-6) -> np.ndarray:
    """Project 3-D points [N, 3] (target camera coordinates) into a pinhole camera ``k`` at ``size`` and
    z-buffer them (:func:`zbuffer`). Returns [h, w] float32 depth along the target's axis."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1) & (pts[:, 2] > min_depth_m)]
    x, y, z = pts[:, 0] / pts[:, 2], pts[:, 1] / pts[:, 2], pts[:, 2]
    return zbuffer(k[0, 0] * x + k[0, 1] * y + k[0, 2], k[1, 1] * y + k[1, 2], z, size)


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
    d = np.asarray(depth_m, dtype=np.float64)
    if rays.shape[:2] != d.shape:
        raise InputError(f"rays {list(rays.shape[:2])} and depth {list(d.shape)} must cover the same pixels")
    valid = np.isfinite(d) & (d > 0)
    xyz = np.concatenate([rays[valid] * d[valid][:, None], d[valid][:, None]], axis=1)
    moved = xyz @ np.asarray(rotation, np.float64).T + np.asarray(translation_m, np.float64)
    return splat_depth(moved, np.asarray(k_target, np.float64), size_target)
