"""Image files in place of RAW files: 8-bit sRGB JPEG/PNG/TIFF (``--srgb``, linearised with the inverse sRGB
curve) and 16-bit or floating-point linear PNG/TIFF (``--linear``: what a RAW developer, a renderer or a lab
pipeline writes, read as the numbers they hold).

A camera's JPEG engine adds a tone curve and its own processing on top of sRGB, so energy balance between sRGB
frames is approximate; scenes built from them are marked ``radiometry: "srgb-approximate"``. Linear files are as
exact as the pipeline that wrote them (``radiometry: "linear"``).

Every reader checks the image's size from its header against a pixel limit before decoding (a 420 kB PNG can
claim 12000 × 12000 pixels), and refuses a file of the other kind (16-bit data given as sRGB is not cut to its
high byte; 8-bit data given as linear is not read as linear).
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import BinaryIO

import cv2
import numpy as np
import tifffile
from PIL import Image, UnidentifiedImageError

from capture_agent.exif import RawFileError, ShotExif, read_exif
from capture_agent.raw import (
    DEFAULT_MAX_MEGAPIXELS,
    SATURATION_FRACTION,
    LinearFrame,
    RawHeader,
    area_resize,
    check_pixel_count,
    native_stderr_caught,
)
from defocus_common.errors import InputError
from defocus_common.sample import srgb_to_linear

SRGB, LINEAR = "srgb", "linear"
"""The two kinds of image file a bracket can be imported from (a :class:`~capture_agent.frames.Taken`'s kind)."""

SATURATED_CODE = 254 / 255
"""An 8-bit sRGB code at or above this counts as clipped."""

# Every open goes through open_image, which checks the size against the caller's limit (stricter than PIL's
# own decompression-bomb guard, which raises at 2 × 89 MP with a message of its own).
Image.MAX_IMAGE_PIXELS = None

_TIFF_MAGIC = (b"II*\x00", b"MM\x00*")
_GREY_DEEP_MODES = ("I;16", "I;16B", "I;16L", "I", "F")
"""PIL's modes of single-channel images deeper than 8 bits (depth maps, linear grey)."""


def open_image(
    path: Path | BinaryIO, name: str | None = None, max_megapixels: float = DEFAULT_MAX_MEGAPIXELS
) -> Image.Image:
    """PIL's image of ``path`` (or a binary handle, called ``name``), its pixels not yet decoded; a missing or
    unreadable file, or one over ``max_megapixels``, gets a one-line error naming it."""
    name = name or str(path)
    try:
        img = Image.open(path)
    except FileNotFoundError:
        raise FileNotFoundError(f"{name}: no such file") from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as error:
        raise InputError(f"{name}: not an image this tool can read ({error})") from None
    try:
        check_pixel_count(img.size[0], img.size[1], max_megapixels, name)
    except BaseException:
        img.close()
        raise
    return img


def _decoded(img: Image.Image, name: str, mode: str) -> np.ndarray:
    """``img``'s pixels in ``mode``; a file whose data ends early or is damaged gets one line naming it."""
    try:
        return np.asarray(img.convert(mode))
    except (OSError, SyntaxError, ValueError) as error:
        raise InputError(f"{name}: its image data could not be decoded ({error})") from None


def _stored_bits(img: Image.Image) -> int:
    """Bits per sample as stored: PIL opens a 16-bit RGB PNG or TIFF as mode "RGB" (cut to 8 bits on decode);
    its tile's raw mode ("RGB;16B") keeps the stored depth."""
    if img.mode in _GREY_DEEP_MODES:
        return 16
    rawmode = str(img.tile[0].args[0] if isinstance(img.tile[0].args, tuple) else img.tile[0].args) if img.tile else ""
    return 16 if ";16" in rawmode or ";32" in rawmode else 8


def load_srgb(
    path: Path | BinaryIO, name: str | None = None, max_megapixels: float = DEFAULT_MAX_MEGAPIXELS
) -> np.ndarray:
    """An 8-bit sRGB image as linear RGB [H, W, 3] float32 in [0, 1]. Refuses 16-bit images (a depth map, or
    linear data) and images with transparent pixels (what is behind them is unknown)."""
    path_name = name or str(path)
    with open_image(path, path_name, max_megapixels) as img:
        if img.mode in _GREY_DEEP_MODES:
            raise InputError(f"{path_name}: colour image must be RGB, got mode {img.mode} (a depth map?)")
        _check_bits(_stored_bits(img), SRGB, path_name)
        if "A" in img.getbands() or (img.mode == "P" and "transparency" in img.info):
            alpha = _decoded(img, path_name, "RGBA")[..., 3]
            clear = float(np.mean(alpha < 255))
            if clear > 0:
                raise InputError(
                    f"{path_name}: {100 * clear:.1f} % of its pixels are transparent; flatten it onto its background "
                    "first (what is behind a transparent pixel is unknown)"
                )
        rgb8 = _decoded(img, path_name, "RGB")
    return srgb_to_linear(rgb8.astype(np.float32) / 255.0)


def _tiff_format(data: bytes, name: str) -> tuple[tuple[int, int], int]:
    try:
        with tifffile.TiffFile(io.BytesIO(data)) as tif:
            page = tif.pages.first
            return (int(page.imagewidth), int(page.imagelength)), int(page.bitspersample)
    except (tifffile.TiffFileError, ValueError, IndexError, OSError, KeyError) as error:
        raise InputError(f"{name}: not a TIFF file this tool can read ({error})") from None


def _image_format(data: bytes, name: str, max_megapixels: float) -> tuple[tuple[int, int], int]:
    """(width, height) and bits per sample from the header, the size checked against ``max_megapixels``."""
    if data.startswith(_TIFF_MAGIC):  # tifffile reads float and 16-bit TIFFs PIL cannot open
        size, bits = _tiff_format(data, name)
        check_pixel_count(size[0], size[1], max_megapixels, name)
        return size, bits
    with open_image(io.BytesIO(data), name, max_megapixels) as img:
        return (int(img.size[0]), int(img.size[1])), _stored_bits(img)


def _check_bits(bits: int, kind: str, name: str) -> None:
    if kind == SRGB and bits != 8:
        raise InputError(
            f"{name}: holds {bits}-bit samples, not 8-bit sRGB; for linear 16-bit or float images pass --linear"
        )
    if kind == LINEAR and bits == 8:
        raise InputError(f"{name}: holds 8-bit samples: 8-bit images are sRGB-encoded; pass --srgb instead of --linear")


def read_image_header(
    data: bytes, name: str, kind: str = SRGB, max_megapixels: float = DEFAULT_MAX_MEGAPIXELS
) -> RawHeader:
    """EXIF (where the file has any) and size of an image file of ``kind``; white balance is the file's own
    (1, 1, 1). Nothing is decoded; a file of the other kind (8-bit for linear, 16-bit for sRGB) is refused."""
    size, bits = _image_format(data, name, max_megapixels)
    _check_bits(bits, kind, name)
    try:
        exif = read_exif(data, name=name)
    except RawFileError:  # a PNG without EXIF: every value must come from the command line
        exif = ShotExif(None, None, None, None, None, None, "")
    return RawHeader(exif, (1.0, 1.0, 1.0), "as shot", size)


def _linear_pixels(data: bytes, name: str, max_megapixels: float) -> np.ndarray:
    """The stored samples of a 16-bit or float RGB PNG/TIFF, [H, W, 3], as their own dtype; its size and depth
    checked from the header first."""
    _check_bits(_image_format(data, name, max_megapixels)[1], LINEAR, name)
    if data.startswith(_TIFF_MAGIC):
        try:
            pixels = tifffile.imread(io.BytesIO(data), key=0)
        except Exception as error:  # tifffile raises many types on damaged strips and codecs
            raise InputError(f"{name}: its image data could not be decoded ({error})") from None
    elif data.startswith(b"\x89PNG\r\n\x1a\n"):
        said: list[str] = []
        with native_stderr_caught(said, "libpng "):
            pixels = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if pixels is None or said:
            reason = "; ".join(said) or "damaged or truncated PNG"
            raise InputError(f"{name}: its image data could not be decoded ({reason})")
        if pixels.ndim == 3:
            pixels = pixels[..., [2, 1, 0, 3][: pixels.shape[2]]]  # OpenCV's BGR(A) to RGB(A)
    else:
        raise InputError(f"{name}: --linear reads 16-bit or float PNG and TIFF files; this is neither")
    if pixels.dtype not in (np.uint16, np.float16, np.float32, np.float64):
        raise InputError(f"{name}: --linear reads 16-bit integer or float samples, got {pixels.dtype}")
    if pixels.ndim != 3 or pixels.shape[2] not in (3, 4):
        raise InputError(f"{name}: --linear needs an RGB image, got samples of shape {list(pixels.shape)}")
    if pixels.shape[2] == 4:
        opaque = np.iinfo(pixels.dtype).max if pixels.dtype == np.uint16 else 1.0
        clear = float(np.mean(pixels[..., 3] < opaque))
        if clear > 0:
            raise InputError(f"{name}: {100 * clear:.1f} % of its pixels are transparent; flatten it first")
        pixels = pixels[..., :3]
    return pixels


def _linear_rgb(data: bytes, name: str, max_megapixels: float) -> tuple[np.ndarray, np.ndarray]:
    """Linear RGB float32 (1.0 = the file's white: 65535 for 16-bit, 1.0 for float) and where it clipped
    (16-bit samples at the top of their range; float files record no clipping)."""
    pixels = _linear_pixels(data, name, max_megapixels)
    if pixels.dtype == np.uint16:
        rgb = pixels.astype(np.float32) / np.float32(65535)
        return rgb, (rgb >= SATURATION_FRACTION).any(axis=-1)
    rgb = pixels.astype(np.float32)
    if not np.isfinite(rgb).all() or (rgb < 0).any():
        raise InputError(f"{name}: linear samples must be finite and ≥ 0")
    return rgb, np.zeros(rgb.shape[:2], dtype=bool)


def decode_image(
    data: bytes, kind: str, working_size: tuple[int, int] | None, name: str,
    max_megapixels: float = DEFAULT_MAX_MEGAPIXELS,
) -> LinearFrame:  # fmt: skip
    """An image file's bytes (``kind`` :data:`SRGB` or :data:`LINEAR`) as a :class:`LinearFrame` at
    ``working_size`` (width, height; default its own). Each kind's reader checks the header (size, depth) first."""
    try:
        if kind == SRGB:
            rgb = load_srgb(io.BytesIO(data), name, max_megapixels)
            clipped = (rgb >= srgb_to_linear(np.float32(SATURATED_CODE))).any(axis=-1)
        else:
            rgb, clipped = _linear_rgb(data, name, max_megapixels)
    except InputError as error:
        raise RawFileError(str(error)) from None
    h, w = rgb.shape[:2]
    size = (w, h) if working_size is None else tuple(int(v) for v in working_size)
    if size[0] > w or size[1] > h or min(size) < 1:
        raise InputError(f"working resolution {size[0]}×{size[1]} must be at most the image's {w}×{h}")
    if size != (w, h):
        rgb = area_resize(rgb, size)
        clipped = area_resize(clipped.astype(np.float32), size) > 0
    return LinearFrame(rgb, clipped, (1.0, 1.0, 1.0), w / size[0], (w, h))
