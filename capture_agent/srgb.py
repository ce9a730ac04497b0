"""sRGB frames (JPEG, PNG, TIFF) in place of RAW files, for brackets shot without RAW: linearised with the inverse
sRGB curve. A camera's JPEG engine adds a tone curve and its own processing on top of sRGB, so energy balance
between such frames is approximate; scenes built from them are marked ``radiometry: "srgb-approximate"``.
"""

from __future__ import annotations

import io

import numpy as np

from capture_agent.depth_file import load_srgb, open_image
from capture_agent.exif import RawFileError, ShotExif, read_exif
from capture_agent.raw import LinearFrame, RawHeader, area_resize
from defocus_common.errors import InputError

SATURATED_CODE = 254 / 255
"""An 8-bit code at or above this (after linearisation: its linear value) counts as clipped."""


def read_srgb_header(data: bytes, name: str) -> RawHeader:
    """EXIF (where the file has any) and size of an sRGB image; white balance is the file's own (1, 1, 1)."""
    try:
        exif = read_exif(data, name=name)
    except RawFileError:  # a PNG without EXIF: every value must come from the command line
        exif = ShotExif(None, None, None, None, None, None, "")
    with open_image(io.BytesIO(data), name) as img:  # the header only: the pixels are decoded once, later
        size = img.size
    return RawHeader(exif, (1.0, 1.0, 1.0), "as shot", (int(size[0]), int(size[1])))


def decode_srgb(data: bytes, working_size: tuple[int, int] | None, name: str) -> LinearFrame:
    """An sRGB image's bytes as a :class:`LinearFrame` at ``working_size`` (width, height; default its own)."""
    try:
        rgb = load_srgb(io.BytesIO(data), name)
    except ValueError as error:
        raise RawFileError(str(error)) from None
    clipped = (rgb >= _linear(SATURATED_CODE)).any(axis=-1)
    h, w = rgb.shape[:2]
    size = (w, h) if working_size is None else tuple(int(v) for v in working_size)
    if size[0] > w or size[1] > h or min(size) < 1:
        raise InputError(f"working resolution {size[0]}×{size[1]} must be at most the image's {w}×{h}")
    if size != (w, h):
        rgb = area_resize(rgb, size)
        clipped = area_resize(clipped.astype(np.float32), size) > 0
    return LinearFrame(rgb, clipped, (1.0, 1.0, 1.0), w / size[0], (w, h))


def _linear(code: float) -> float:
    return float(((code + 0.055) / 1.055) ** 2.4)
