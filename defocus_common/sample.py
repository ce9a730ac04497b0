"""The shipped sample RGB-D frame (TUM RGB-D, CC BY 4.0; see ``sample_data/tum_rgbd/SOURCE.md``)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
from PIL import Image
from scipy import ndimage

from defocus_common.errors import InputError

TUM_DEPTH_UNITS_M = 1.0 / 5000.0
"""Metres per unit of the TUM 16-bit depth PNG."""


@dataclass(frozen=True)
class SampleScene:
    """One RGB-D frame.

    Attributes:
        rgb_linear: [H, W, 3] float32 linear radiometry in [0, 1] (sRGB transfer curve removed).
        depth_m: [H, W] float32 metres, 0 where the sensor gave no depth.
        intrinsics: 3×3 float64 pinhole matrix of the depth/colour camera in pixels.
        source: path of the folder the frame was read from.
    """

    rgb_linear: np.ndarray
    depth_m: np.ndarray
    intrinsics: np.ndarray
    source: Path


def srgb_to_linear(encoded: np.ndarray) -> np.ndarray:
    """Invert the sRGB transfer curve (IEC 61966-2-1) of values in [0, 1]; float32 out."""
    v = np.asarray(encoded, dtype=np.float32)
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4).astype(np.float32)


def sample_dir() -> Path:
    """Folder holding the shipped frame and its attribution."""
    return Path(str(resources.files("defocus_common") / "sample_data" / "tum_rgbd"))


def load_sample_scene() -> SampleScene:
    """Read the shipped TUM RGB-D frame (640×480) with its PrimeSense default intrinsics."""
    folder = sample_dir()
    with Image.open(folder / "color.png") as img:
        rgb8 = np.asarray(img.convert("RGB"))
    with Image.open(folder / "depth.png") as img:
        raw = np.asarray(img)
    if raw.shape != rgb8.shape[:2]:
        raise InputError(f"sample depth shape {raw.shape} differs from colour shape {rgb8.shape[:2]}")
    camera = json.loads((folder / "camera_primesense.json").read_text())
    # Open3D stores the matrix column-major.
    intrinsics = np.asarray(camera["intrinsic_matrix"], dtype=np.float64).reshape(3, 3).T
    return SampleScene(
        rgb_linear=srgb_to_linear(rgb8 / 255.0),
        depth_m=(raw.astype(np.float32) * np.float32(TUM_DEPTH_UNITS_M)),
        intrinsics=intrinsics,
        source=folder,
    )


def fill_invalid_nearest(depth_m: np.ndarray) -> np.ndarray:
    """Copy of an [H, W] depth map whose zero (invalid) pixels take the value of the nearest valid pixel."""
    depth = np.asarray(depth_m, dtype=np.float32)
    invalid = ~(depth > 0)
    if invalid.all():
        raise InputError("depth_m has no valid (> 0) pixel to fill from")
    if not invalid.any():
        return depth.copy()
    _, (rows, cols) = ndimage.distance_transform_edt(invalid, return_indices=True)
    return depth[rows, cols]


def linear_to_srgb8(linear: np.ndarray) -> np.ndarray:
    """Encode linear values (clipped to [0, 1]) with the sRGB transfer curve as uint8, for viewing."""
    v = np.clip(np.asarray(linear, dtype=np.float32), 0.0, 1.0)
    encoded = np.where(v <= 0.0031308, v * 12.92, 1.055 * v ** (1.0 / 2.4) - 0.055)
    return np.round(encoded * 255.0).astype(np.uint8)
