"""Small PNGs of a spool scene for the field page: its frames in sRGB on one white level, its RealSense depth in
colour (OpenCV's turbo map over the 1st–99th percentile, no measurement black)."""

from __future__ import annotations

import io
import re
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from defocus_common.sample import linear_to_srgb8
from defocus_common.scene import read_scene

THUMBNAIL_WIDTH = 320
"""Pixels across a thumbnail (a phone shows two side by side)."""
KIND = re.compile(r"aif|depth|(blurred|focus-step)-f(\d+(?:\.\d+)?)")


def thumbnail_kinds(scene_dir: Path) -> list[str]:
    """The thumbnails a scene offers: ``aif``, ``blurred-f<N>`` per blurred frame, ``focus-step-f<N>`` for a
    focus-stepped frame, ``depth`` with RealSense depth."""
    info = read_scene(scene_dir, mmap=True, values=False).info
    kinds = ["aif", *(f"blurred-f{f.f_number:g}" for f in info.blurred)]
    if info.focus_stepped is not None:
        kinds.append(f"focus-step-f{info.focus_stepped.f_number:g}")
    return kinds + (["depth"] if info.realsense is not None else [])


def thumbnail_png(scene_dir: Path, kind: str) -> bytes | None:
    """The PNG of ``kind`` (``aif``, ``blurred-f<N>``, ``focus-step-f<N>``, ``depth``) of the scene in
    ``scene_dir``; None when the scene has no such frame."""
    match = KIND.fullmatch(kind)
    if match is None:
        return None
    scene = read_scene(scene_dir, mmap=True)
    info = scene.info
    if kind == "depth":
        if scene.realsense_depth_m is None:
            return None
        return _png(_colour_depth(np.asarray(scene.realsense_depth_m)))
    if kind == "aif":
        frame = info.aif
    else:
        role = "blurred" if match.group(1) == "blurred" else "focus_step"
        frame = next((f for f in info.frames if f.role == role and f"{f.f_number:g}" == match.group(2)), None)
        if frame is None:
            return None
    white = max(float(np.percentile(scene.aif_image[::4, ::4], 99.5)), 1e-6)
    return _png(linear_to_srgb8(np.asarray(scene.image(frame)) / white))


def _colour_depth(depth_m: np.ndarray) -> np.ndarray:
    valid = depth_m > 0
    if not valid.any():
        return np.zeros((*depth_m.shape, 3), np.uint8)
    lo, hi = np.percentile(depth_m[valid], [1, 99])
    scaled = np.clip((depth_m - lo) / max(hi - lo, 1e-6), 0.0, 1.0)
    colour = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1]
    return np.where(valid[..., None], colour, 0).astype(np.uint8)


def _png(rgb: np.ndarray) -> bytes:
    image = Image.fromarray(np.ascontiguousarray(rgb))
    if image.width > THUMBNAIL_WIDTH:
        image = image.resize((THUMBNAIL_WIDTH, max(1, round(image.height * THUMBNAIL_WIDTH / image.width))))
    out = io.BytesIO()
    image.save(out, format="PNG")
    return out.getvalue()
