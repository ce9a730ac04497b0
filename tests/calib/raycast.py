"""An independent renderer of calibration views: every pixel's rays traced back through a Brown–Conrady lens
(OpenCV's ``undistortPoints``) onto the ChArUco board, several rays a pixel, with sensor noise and 8-bit
quantisation. It shares nothing with the homography renderer of ``test_calibration`` but the board image and the
poses, so a fit that passes on both is not tuned to one renderer's conventions."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from tests.calib.test_calibration import DSLR_K, DSLR_SIZE, PX_PER_M, RIG, RS_K, RS_SIZE, SPEC, views

DSLR_DIST = np.array([-0.09, 0.05, 0.0004, -0.0003, -0.01])
"""The ray-cast DSLR's lens: a 50 mm-like barrel, with some k3 and decentring."""
RS_DIST = np.array([0.12, -0.25, 0.0006, 0.0002, 0.1])
"""The ray-cast RealSense colour lens (the SDK reports Brown–Conrady coefficients of this order)."""
NOISE_DN = 1.5
DSLR_RAYS, RS_RAYS = 2, 8
"""Rays a pixel, per axis: enough that neighbouring rays meet the board less than one board pixel apart at the
views' distances (the DSLR's pixel covers ~2 board pixels there, the RealSense's ~7.5). A sensor integrates the
light over its whole pixel; fewer rays point-sample the squares' edges and their staircase moves the detected
corners (RealSense, 2×2 rays: 0.142 px RMS against 0.084 at 4×4 and 0.076 at 8×8)."""


def pixel_rays(k: np.ndarray, dist: np.ndarray, size: tuple[int, int], rays: int) -> np.ndarray:
    """For each of ``rays``² sub-pixel offsets, every pixel's ray through the lens as normalised undistorted
    coordinates [rays²·H, W, 2] float32 (1e-7 of a ray's slope: 0.1 µm on the board), the offsets' images one
    below the other: the same for every view of one camera. OpenCV's iterative ``undistortPoints``
    traces the pixel centres (and a one-pixel margin); a ray at a sub-pixel offset is the bilinear mix of its four
    neighbours' (the lens is smooth on that scale: within 1e-4 px of tracing every offset, far below the corners'
    noise)."""
    w, h = size
    offsets = (np.arange(rays) + 0.5) / rays - 0.5
    ys, xs = np.mgrid[-1 : h + 1, -1 : w + 1].astype(np.float64)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-12)
    grid = cv2.undistortPoints(np.stack([xs, ys], -1).reshape(-1, 1, 2), k, dist, criteria=criteria)
    grid = grid.reshape(h + 2, w + 2, 2)
    out = []
    for dy in offsets:
        for dx in offsets:
            x0, y0 = 1 + int(np.floor(dx)), 1 + int(np.floor(dy))  # the grid's index of the neighbour above-left
            fx, fy = dx - np.floor(dx), dy - np.floor(dy)
            rows = [(1 - fx) * grid[y : y + h, x0 : x0 + w] + fx * grid[y : y + h, x0 + 1 : x0 + w + 1]
                    for y in (y0, y0 + 1)]  # fmt: skip
            out.append((1 - fy) * rows[0] + fy * rows[1])
    return np.concatenate(out).astype(np.float32)


def raycast(board: np.ndarray, rays: np.ndarray, size: tuple[int, int], rotation: np.ndarray, translation: np.ndarray,
            rng: np.random.Generator) -> np.ndarray:  # fmt: skip
    """The board (uint8, PX_PER_M pixels per metre, pixel i's centre at (i + ½)/PX_PER_M) seen along ``rays``
    (:func:`pixel_rays`) from a camera at ``rotation``, ``translation`` (board → camera, metres): each ray met
    with the board plane, the board sampled there (white around it), the rays of a pixel averaged, sensor noise
    added, quantised to 8 bits. [H, W] uint8. Only the pixels near the board are traced (found on every 8th
    pixel's ray, with a 16 px margin): the others see white."""
    w, h = size
    grid = rays.reshape(-1, h, w, 2)
    to_board = np.array([[PX_PER_M, 0, -0.5], [0, PX_PER_M, -0.5], [0, 0, 1]])  # metres → board pixel indices
    plane = to_board @ np.linalg.inv(np.c_[rotation[:, :2], translation])  # normalised image → board
    step, margin = 8, 16  # where the board is: every 8th pixel's ray, widened by 16 px
    coarse = cv2.perspectiveTransform(np.ascontiguousarray(grid[len(grid) // 2, ::step, ::step]), plane)
    rows, cols = np.nonzero((coarse[..., 0] >= 0) & (coarse[..., 0] < board.shape[1]) & (coarse[..., 1] >= 0)
                            & (coarse[..., 1] < board.shape[0]))  # fmt: skip
    image = np.full((h, w), 255.0)
    if len(rows):
        y0, y1 = max(0, step * rows.min() - margin), min(h, step * rows.max() + margin + 1)
        x0, x1 = max(0, step * cols.min() - margin), min(w, step * cols.max() + margin + 1)
        near = np.ascontiguousarray(grid[:, y0:y1, x0:x1]).reshape(-1, x1 - x0, 2)
        samples = cv2.remap(board, cv2.perspectiveTransform(near, plane), None, cv2.INTER_LINEAR, borderValue=255)
        image[y0:y1, x0:x1] = samples.reshape(len(grid), y1 - y0, x1 - x0).mean(axis=0)
    image += rng.normal(0.0, NOISE_DN, (h, w))
    return np.clip(np.round(image), 0, 255).astype(np.uint8)


def write_raycast_views(root: Path, count: int, seed: int, rs_rays: int = RS_RAYS) -> Path:
    """The board at ``count`` poses (:func:`views`), ray-cast into root/dslr and root/realsense (same file stems),
    ``rs_rays``² rays a RealSense pixel."""
    (root / "dslr").mkdir()
    (root / "realsense").mkdir()
    board = SPEC.image(PX_PER_M)
    rng = np.random.default_rng(100 + seed)
    pose = RIG.from_dslr
    dslr_grid = pixel_rays(DSLR_K, DSLR_DIST, DSLR_SIZE, DSLR_RAYS)
    rs_grid = pixel_rays(RS_K, RS_DIST, RS_SIZE, rs_rays)
    for i, (rotation, translation) in enumerate(views(count, seed)):
        dslr = raycast(board, dslr_grid, DSLR_SIZE, rotation, translation, rng)
        rs = raycast(board, rs_grid, RS_SIZE, pose.R @ rotation, pose.R @ translation + pose.t, rng)
        cv2.imwrite(str(root / "dslr" / f"view{i:02d}.png"), dslr)
        cv2.imwrite(str(root / "realsense" / f"view{i:02d}.png"), rs)
    return root
