"""What the simulated rig looks at: an RGB-D pair at the working resolution, and its loading."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from capture_agent.depth_file import load_depth_map
from capture_agent.images import load_srgb
from capture_agent.raw import DEFAULT_MAX_MEGAPIXELS, area_resize
from defocus_common.camera import PinholeCamera
from defocus_common.errors import InputError
from defocus_common.sample import fill_invalid_nearest, load_sample_scene, sample_dir


@dataclass(frozen=True)
class SimScene:
    """A scene for the simulator.

    Attributes:
        radiance: [H, W, 3] float32 linear radiance (1.0 ≈ a white surface at the base exposure).
        depth_m: [H, W] float32 metres, > 0 everywhere (holes of the source filled from neighbours).
        measured: [H, W] bool, where the source had a depth measurement (the rest is filled).
        fx, fy, cx, cy: pinhole intrinsics of the DSLR at this resolution, pixels.
    """

    radiance: np.ndarray
    depth_m: np.ndarray
    measured: np.ndarray
    fx: float
    fy: float
    cx: float
    cy: float

    @property
    def camera(self) -> PinholeCamera:
        """The DSLR at this resolution (no distortion)."""
        return PinholeCamera.from_intrinsics(self.fx, self.fy, self.cx, self.cy, self.size)

    @property
    def size(self) -> tuple[int, int]:
        """(width, height)."""
        return self.radiance.shape[1], self.radiance.shape[0]


def _even(image: np.ndarray) -> np.ndarray:
    h, w = image.shape[:2]
    return image[: h - h % 2, : w - w % 2]


def make_sim_scene(
    rgb_linear: np.ndarray,
    depth_m: np.ndarray,
    fx: float,
    fy: float | None = None,
    cx: float | None = None,
    cy: float | None = None,
    resolution: tuple[int, int] | None = None,
) -> SimScene:
    """Build a :class:`SimScene`, optionally resampled to ``resolution`` (width, height; intrinsics scale).

    Colour is area-averaged, depth nearest-sampled (a mean of two surfaces is neither). H and W are
    cropped to even numbers (the Bayer quad).
    """
    rgb = np.asarray(rgb_linear, dtype=np.float32)
    depth = np.asarray(depth_m, dtype=np.float32)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise InputError(f"colour image must be [H, W, 3], got {list(rgb.shape)}")
    if depth.shape != rgb.shape[:2]:
        raise InputError(f"depth shape {list(depth.shape)} must match the colour image's {list(rgb.shape[:2])}")
    if not np.isfinite(depth).all() or (depth < 0).any():
        raise InputError("depth must hold finite values ≥ 0 m (0 = no measurement)")
    if fx <= 0 or (fy is not None and fy <= 0):
        raise InputError(f"fx and fy must be > 0 pixels, got {fx}, {fy}")
    h, w = depth.shape
    fy = fx if fy is None else fy
    cx = (w - 1) / 2.0 if cx is None else cx
    cy = (h - 1) / 2.0 if cy is None else cy
    measured = depth > 0
    filled = fill_invalid_nearest(depth)
    if resolution is not None and tuple(resolution) != (w, h):
        rw, rh = int(resolution[0]), int(resolution[1])
        if not (2 <= rw <= w and 2 <= rh <= h):
            raise InputError(f"working resolution {rw}×{rh} must be between 2×2 and the scene image's {w}×{h}")
        rgb = area_resize(rgb, (rw, rh))
        rows = ((np.arange(rh) + 0.5) * h / rh).astype(int)
        cols = ((np.arange(rw) + 0.5) * w / rw).astype(int)
        filled, measured = filled[np.ix_(rows, cols)], measured[np.ix_(rows, cols)]
        sx, sy = rw / w, rh / h
        fx, fy, cx, cy = fx * sx, fy * sy, (cx + 0.5) * sx - 0.5, (cy + 0.5) * sy - 0.5
    return SimScene(
        radiance=_even(rgb).astype(np.float32),
        depth_m=_even(filled).astype(np.float32),
        measured=_even(measured),
        fx=float(fx),
        fy=float(fy),
        cx=float(cx),
        cy=float(cy),
    )


def load_rgbd(
    color: Path, depth: Path, depth_scale: float | None = None, max_megapixels: float = DEFAULT_MAX_MEGAPIXELS
) -> tuple[np.ndarray, np.ndarray]:
    """Read a colour image (8-bit sRGB-encoded → linear) and a depth map (.npy metres, or a 16-bit PNG with
    ``depth_scale`` units per metre), each at most ``max_megapixels``. Returns (rgb_linear [H, W, 3] float32,
    depth_m [H, W] float32)."""
    return load_srgb(color, max_megapixels=max_megapixels), load_depth_map(depth, depth_scale, max_megapixels)


def sample_frame_size() -> tuple[int, int]:
    """(width, height) of the shipped TUM frame, read from its header."""
    with Image.open(sample_dir() / "color.png") as img:
        return img.size


def sample_sim_scene(resolution: tuple[int, int] | None = None) -> SimScene:
    """The shipped TUM RGB-D frame as a :class:`SimScene` (its own intrinsics)."""
    sample = load_sample_scene()
    k = sample.intrinsics
    return make_sim_scene(sample.rgb_linear, sample.depth_m, k[0, 0], k[1, 1], k[0, 2], k[1, 2], resolution)
