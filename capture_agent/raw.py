"""RAW → linear RGB with rawpy (LibRaw): no gamma, no tone curve, one white balance for a whole scene.

Per channel: subtract the black level, divide by (white − black), multiply by the white-balance gain;
each 2×2 Bayer quad becomes one RGB pixel (half size: R, mean of the two greens, B), then an area
average (OpenCV's INTER_AREA) brings the image to the working resolution. Both steps preserve the mean, so the
energy-balance arithmetic stays exact. Pixels at the white level are tracked as saturated.

Every entry point raises :class:`RawFileError` naming the file: for LibRaw's own exceptions (reading the
header's white balance and exposure makes LibRaw unpack the pixels, so that too is inside the handling), for
a sensor larger than the pixel limit (checked from the header before anything is unpacked), for files whose
image data runs past their end (truncated copies, headers without pixels), for data LibRaw reports as
corrupted (its stderr chatter is caught and turned into that one line, never shown), and for mosaics that
hold no picture (every value at or far below the black level, or none above its read noise).
"""

from __future__ import annotations

import contextlib
import io
import logging
import os
import sys
import tempfile
import threading
from collections.abc import Iterator
from dataclasses import dataclass

import cv2
import numpy as np
import rawpy
import tifffile

from capture_agent.exif import LibRawReading, RawFileError, ShotExif, read_exif
from defocus_common.errors import InputError

SATURATION_FRACTION = 0.98
"""A raw value above black + this × (white − black) counts as saturated."""
FAR_BELOW_BLACK = 0.02
"""A raw value more than this × (white − black) below the black level is not sensor noise."""
FAR_BELOW_LIMIT = 0.25
"""A mosaic with more than this fraction of its values far below the black level is damaged."""
NO_PICTURE_FRACTION = 0.002
"""A mosaic whose brightest 0.1 % of values stay within this × (white − black) (at least 16 codes) of the black
level holds no picture: read noise only (pixels never written, a frame with the lens cap on)."""
EMPTY_ROWS_LIMIT = 0.05
"""A mosaic with more than this fraction of its rows holding one value each, below saturation, has rows no sensor
wrote: a short compressed stream that the decoder filled out (no sensor's noise leaves a row constant)."""
DEFAULT_MAX_MEGAPIXELS = 64.0
"""The largest image an import decodes unless told otherwise (``--max-megapixels``): a decoded frame takes
about 20 bytes per pixel at its peak, so 64 MP stays within a 2 GB single-board computer."""

# tifffile reports what it cannot parse through logging ("TiffTag …: invalid value offset"); _check_extent
# probes files that are not TIFF at all, so those lines are not news.
logging.getLogger("tifffile").setLevel(logging.CRITICAL)


@dataclass(frozen=True)
class LinearFrame:
    """One decoded frame.

    Attributes:
        rgb: [H, W, 3] float32 linear RGB, 1.0 = the sensor's white level after white balance of green.
        saturated: [H, W] bool, True where any raw pixel behind the output pixel was saturated.
        white_balance: (R, G, B) gains applied, green = 1.
        downsample: sensor pixels per output pixel along each axis (pixel pitch scales by this).
        sensor_size: (width, height) of the visible raw image in pixels.
    """

    rgb: np.ndarray
    saturated: np.ndarray
    white_balance: tuple[float, float, float]
    downsample: float
    sensor_size: tuple[int, int]


@dataclass(frozen=True)
class RawHeader:
    """What a RAW file says about itself before its pixels are unpacked.

    Attributes:
        exif: the exposure (EXIF, then LibRaw's reading of the maker notes).
        white_balance: (R, G, B) gains, green = 1: the as-shot balance, or the body's daylight balance
            where the as-shot one is unusable (some CRW bodies write [-1, …]).
        white_balance_source: ``"as shot"`` or ``"daylight"``.
        sensor_size: (width, height) of the visible raw image in pixels.
    """

    exif: ShotExif
    white_balance: tuple[float, float, float]
    white_balance_source: str
    sensor_size: tuple[int, int]


_STDERR = threading.Lock()
_LIBRAW_PREFIX = "unknown file: "


@contextlib.contextmanager
def native_stderr_caught(said: list[str], prefix: str) -> Iterator[None]:
    """Route file descriptor 2 to a scratch file while a C library runs that reports damaged data on stderr
    itself (LibRaw: "unknown file: data corrupted at …", libpng: "libpng error: …"). Its lines, those starting
    with ``prefix``, are appended to ``said``; anything else that reached stderr meanwhile (another thread's
    progress bar) is written back."""
    with _STDERR, tempfile.TemporaryFile() as sink:
        sys.stderr.flush()
        saved = os.dup(2)
        os.dup2(sink.fileno(), 2)
        try:
            yield
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            sink.seek(0)
            text = sink.read().decode("utf-8", "replace")
            others = []
            for line in text.splitlines(keepends=True):
                if line.startswith(prefix):
                    said.append(line.strip())
                else:
                    others.append(line)
            if others:
                sys.stderr.write("".join(others))
                sys.stderr.flush()


def _libraw_quiet(said: list[str]) -> contextlib.AbstractContextManager[None]:
    return native_stderr_caught(said, _LIBRAW_PREFIX)  # LibRaw names a buffer "unknown file"


def _libraw_complaint(said: list[str]) -> str:
    return "; ".join(line.removeprefix(_LIBRAW_PREFIX) for line in said)


def _check_extent(data: bytes, name: str) -> None:
    """Refuse a TIFF-based RAW (DNG, CR2, NEF, ARW, …) whose image strips or tiles end past the file's end:
    LibRaw would fill the missing part with whatever memory held. Files tifffile cannot parse are left to
    LibRaw."""
    try:
        with tifffile.TiffFile(io.BytesIO(data)) as tif:
            pages = list(tif.pages)
            while pages:
                page = pages.pop()
                if not isinstance(page, tifffile.TiffPage):
                    continue
                ends = [o + c for o, c in zip(page.dataoffsets, page.databytecounts, strict=False) if c > 0]
                if ends and max(ends) > len(data):
                    raise RawFileError(
                        f"{name}: truncated: its image data runs to byte {max(ends)} but the file has "
                        f"{len(data)} bytes (copy it again from the card)"
                    )
                pages.extend(page.pages or ())
    except RawFileError:
        raise
    except Exception:  # not TIFF-based (CRW, CR3, RAF, RW2 …) or a header tifffile cannot walk
        return


def check_pixel_count(width: int, height: int, max_megapixels: float, name: str) -> None:
    """Refuse an image of ``width`` × ``height`` pixels above ``max_megapixels`` before it is decoded."""
    megapixels = width * height / 1e6
    if megapixels > max_megapixels:
        raise RawFileError(
            f"{name}: {width}×{height} pixels ({megapixels:.0f} MP) is over the limit of {max_megapixels:g} MP; "
            "pass --max-megapixels to decode a larger image (about 20 bytes of memory per pixel)"
        )


@contextlib.contextmanager
def _open(data: bytes, name: str, max_megapixels: float) -> Iterator[tuple[rawpy.RawPy, list[str]]]:
    """LibRaw's handle on ``data``, its size checked, and the list its stderr complaints go to (wrap the LibRaw
    calls in ``_libraw_quiet`` of it); every LibRaw exception raised inside (unpacking included) becomes one
    :class:`RawFileError` naming the file, with those complaints."""
    said: list[str] = []
    try:
        with _libraw_quiet(said):
            raw = rawpy.imread(io.BytesIO(data))
    except Exception as error:  # LibRawError subclasses, and ValueError/OSError from the buffer
        hint = _image_hint(data)
        raise RawFileError(f"{name}: not a RAW file LibRaw can read ({_reason(error, said)}){hint}") from None
    with raw:
        sizes = raw.sizes  # the header's: reading it unpacks nothing
        check_pixel_count(int(sizes.raw_width), int(sizes.raw_height), max_megapixels, name)
        try:
            yield raw, said
        except rawpy.LibRawError as error:
            raise RawFileError(f"{name}: its image data could not be unpacked ({_reason(error, said)})") from None


IMAGE_MAGIC = {b"\xff\xd8\xff": "a JPEG image", b"\x89PNG\r\n\x1a\n": "a PNG image", b"II*\x00": "a TIFF file",
               b"MM\x00*": "a TIFF file"}  # fmt: skip


def _image_hint(data: bytes) -> str:
    """For a file LibRaw refused: what it is where its first bytes say, and the flag that reads 8-bit images."""
    kind = next((kind for magic, kind in IMAGE_MAGIC.items() if data.startswith(magic)), None)
    if kind is None:
        return ""
    return (
        f"; it is {kind}: for 8-bit sRGB JPEG/PNG/TIFF files pass --srgb (approximate radiometry), for 16-bit or "
        "float linear PNG/TIFF files --linear"
    )


def _reason(error: BaseException, said: list[str]) -> str:
    text = error.args[0] if error.args else type(error).__name__
    text = text.decode("utf-8", "replace") if isinstance(text, bytes) else str(text)
    return "; ".join(v for v in (text, _libraw_complaint(said)) if v)


def _gains(values) -> list[float] | None:
    gains = [float(g) for g in list(values)[:3]]
    if len(gains) < 3 or not all(np.isfinite(gains)) or min(gains) <= 0:
        return None
    return gains


def read_header(data: bytes, name: str = "RAW file", max_megapixels: float = DEFAULT_MAX_MEGAPIXELS) -> RawHeader:
    """Read a RAW file's exposure, white balance and size (LibRaw unpacks the pixels to give the first two).

    Raises :class:`RawFileError` naming ``name`` if LibRaw cannot open or unpack it, it is larger than
    ``max_megapixels``, it is truncated, or no usable white balance or exposure is recorded.
    """
    _check_extent(data, name)
    with _open(data, name, max_megapixels) as (raw, said), _libraw_quiet(said):
        other = raw.other
        reading = LibRawReading(
            f_number=float(other.aperture),
            exposure_s=float(other.shutter_speed),
            iso=float(other.iso_speed),
            focal_length_mm=float(other.focal_length),
        )
        recorded = list(raw.camera_whitebalance)[:3]
        as_shot, daylight = _gains(recorded), _gains(raw.daylight_whitebalance)
        sizes = raw.sizes
    gains, source = (as_shot, "as shot") if as_shot is not None else (daylight, "daylight")
    if gains is None:
        raise RawFileError(
            f"{name}: neither the as-shot white balance {recorded} nor the body's daylight balance is usable"
        )
    return RawHeader(
        exif=read_exif(data, name=name, libraw=reading),
        white_balance=(gains[0] / gains[1], 1.0, gains[2] / gains[1]),
        white_balance_source=source,
        sensor_size=(int(sizes.width), int(sizes.height)),
    )


def _check_picture(mosaic: np.ndarray, black: np.ndarray, white: float, name: str) -> None:
    """Refuse a mosaic without a picture: all at or below black (pixels never written), or mostly far below
    it (a truncated compressed stream decoded as garbage). Read noise around black is normal."""
    if mosaic.size == 0:
        raise RawFileError(f"{name}: holds no image data (0 pixels)")
    level = float(black.min())
    if float(mosaic.max()) <= level:
        raise RawFileError(
            f"{name}: holds no image data: every raw value is at or below the black level {level:g} "
            "(truncated, or written without pixels)"
        )
    sample = mosaic[::4, ::4].astype(np.float32) if min(mosaic.shape) >= 64 else mosaic.astype(np.float32)
    margin = max(16.0, FAR_BELOW_BLACK * (white - level))
    far = float(np.mean(sample < level - margin))
    if far > FAR_BELOW_LIMIT:
        raise RawFileError(
            f"{name}: {100 * far:.0f} % of raw values lie far below the black level {level:g}: the image data "
            "is damaged or truncated"
        )
    top, low = mosaic.max(axis=1), mosaic.min(axis=1)
    empty = (top == low) & (top < level + SATURATION_FRACTION * (white - level))
    if float(np.mean(empty)) > EMPTY_ROWS_LIMIT:
        rows = np.flatnonzero(empty)
        raise RawFileError(
            f"{name}: no signal in {rows.size} of its {mosaic.shape[0]} rows (each holds one value, e.g. row "
            f"{rows[0]}: {int(top[rows[0]])} throughout): the image data is truncated or damaged"
        )
    bright = float(np.quantile(sample, 0.999)) - float(black.max())
    noise = max(16.0, NO_PICTURE_FRACTION * (white - level))
    if bright < noise:
        raise RawFileError(
            f"{name}: holds no picture: its brightest raw values lie within {noise:g} of the black level "
            f"{level:g} (of a range to {white:g}): pixels never written, or shot with the lens cap on"
        )


def area_resize(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Exact area average of a float32 [H, W] or [H, W, C] image to ``size`` (width, height): every input
    pixel contributes by the fraction of it each output pixel covers, so the mean is preserved."""
    return cv2.resize(np.ascontiguousarray(image, dtype=np.float32), size, interpolation=cv2.INTER_AREA)


def decode_raw(
    data: bytes,
    white_balance: tuple[float, float, float],
    working_size: tuple[int, int] | None = None,
    *,
    name: str = "RAW file",
    max_megapixels: float = DEFAULT_MAX_MEGAPIXELS,
) -> LinearFrame:
    """Decode RAW bytes to a :class:`LinearFrame`; ``working_size`` is (width, height), default half size.

    Raises :class:`RawFileError` naming ``name`` for a file LibRaw cannot unpack, reports as corrupted, or
    whose mosaic holds no picture; InputError for a working size above half the sensor.
    """
    _check_extent(data, name)
    with _open(data, name, max_megapixels) as (raw, said):
        with _libraw_quiet(said):
            mosaic = np.array(raw.raw_image_visible, copy=True)
        if said:
            raise RawFileError(f"{name}: LibRaw reports damaged image data ({_libraw_complaint(said)})")
        pattern = np.asarray(raw.raw_pattern)
        colours = raw.color_desc.decode("ascii", "replace")
        black = np.asarray(raw.black_level_per_channel, dtype=np.float32)
        white = float(raw.white_level)
        if pattern.shape != (2, 2) or sorted(colours[int(i)] for i in pattern.ravel()) != ["B", "G", "G", "R"]:
            raise RawFileError(
                f"{name}: unsupported colour filter ({colours}, pattern {pattern.tolist()}); a 2×2 RGGB-type "
                "Bayer mosaic is needed"
            )
        _check_picture(mosaic, black, white, name)
        h, w = (mosaic.shape[0] // 2) * 2, (mosaic.shape[1] // 2) * 2
        planes: dict[str, list[np.ndarray]] = {"R": [], "G": [], "B": []}
        saturated = np.zeros((h // 2, w // 2), dtype=bool)
        for i in range(2):
            for j in range(2):
                index = int(pattern[i, j])
                sub = mosaic[i:h:2, j:w:2]
                level = black[index]
                if white <= level:
                    raise RawFileError(f"{name}: white level {white:g} is not above the black level {level:g}")
                saturated |= sub >= level + SATURATION_FRACTION * (white - level)
                planes[colours[index]].append((sub.astype(np.float32) - level) / np.float32(white - level))
    gains = np.asarray(white_balance, dtype=np.float32)
    rgb_planes = [
        planes["R"][0] * gains[0],
        (planes["G"][0] + planes["G"][1]) * (0.5 * gains[1]),
        planes["B"][0] * gains[2],
    ]
    half = (w // 2, h // 2)
    size = half if working_size is None else tuple(int(v) for v in working_size)
    if size[0] > half[0] or size[1] > half[1] or min(size) < 1:
        raise InputError(f"working resolution {size[0]}×{size[1]} must be at most half the sensor, {half[0]}×{half[1]}")
    if size != half:
        rgb_planes = [area_resize(p, size) for p in rgb_planes]
        saturated = area_resize(saturated.astype(np.float32), size) > 0
    return LinearFrame(
        rgb=np.stack(rgb_planes, axis=-1),
        saturated=saturated,
        white_balance=(float(gains[0]), float(gains[1]), float(gains[2])),
        downsample=w / size[0],
        sensor_size=(int(mosaic.shape[1]), int(mosaic.shape[0])),
    )
