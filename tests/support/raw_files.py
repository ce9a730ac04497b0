"""Real and damaged RAW files for the tests: the shipped Canon crop (see data/raw/SOURCE.md), copies of it with
EXIF values written in, truncated and pixel-less copies."""

from __future__ import annotations

import io
import struct
from fractions import Fraction
from pathlib import Path

import tifffile

CANON_DNG = Path(__file__).parents[1] / "data" / "raw" / "canon550d_colorchart.dng"

_RATIONAL, _SHORT = 5, 3
TAG_EXPOSURE, TAG_FNUMBER, TAG_ISO, TAG_FOCAL, TAG_AS_SHOT_NEUTRAL = 33434, 33437, 34855, 37386, 50728


def canon_bytes() -> bytes:
    return CANON_DNG.read_bytes()


def _entries(data: bytes, ifd: int):
    (count,) = struct.unpack_from("<H", data, ifd)
    for i in range(count):
        at = ifd + 2 + 12 * i
        tag, kind, n = struct.unpack_from("<HHI", data, at)
        yield tag, kind, n, at


def _exif_ifd(data: bytes) -> int:
    assert data[:2] == b"II", "the Canon crop is little-endian"
    (ifd0,) = struct.unpack_from("<I", data, 4)
    for tag, _, _, at in _entries(data, ifd0):
        if tag == 34665:  # ExifOffset
            return struct.unpack_from("<I", data, at + 8)[0]
    raise AssertionError("no EXIF IFD")


def with_exif(data: bytes, *, f_number=None, exposure_s=None, iso=None, focal_length_mm=None) -> bytes:
    """A copy of a little-endian DNG with the given EXIF values written over the ones it holds (in place:
    rationals at their offsets, the ISO short inline), as a body that records them would; a rational given as
    (numerator, denominator) is written as it stands."""
    out = bytearray(data)
    wanted = {TAG_FNUMBER: f_number, TAG_EXPOSURE: exposure_s, TAG_ISO: iso, TAG_FOCAL: focal_length_mm}
    for tag, kind, n, at in _entries(out, _exif_ifd(out)):
        value = wanted.get(tag)
        if value is None:
            continue
        if kind == _RATIONAL and n == 1:
            fraction = value if isinstance(value, tuple) else Fraction(value).limit_denominator(100000)
            numerator, denominator = fraction if isinstance(fraction, tuple) else fraction.as_integer_ratio()
            (offset,) = struct.unpack_from("<I", out, at + 8)
            struct.pack_into("<2I", out, offset, numerator, denominator)
        elif kind == _SHORT and n == 1:
            struct.pack_into("<H", out, at + 8, int(value))
        else:
            raise AssertionError(f"tag {tag} has type {kind} × {n}")
    return bytes(out)


def with_as_shot_neutral(data: bytes, red: tuple[int, int]) -> bytes:
    """A copy whose AsShotNeutral red entry is the rational ``red`` (0/1: an unusable as-shot balance)."""
    out = bytearray(data)
    with tifffile.TiffFile(io.BytesIO(data)) as tif:
        offset = tif.pages[0].tags[TAG_AS_SHOT_NEUTRAL].valueoffset
    struct.pack_into("<2I", out, offset, *red)
    return bytes(out)


def pixel_offset(data: bytes) -> int:
    """Where the image strips of a single-strip DNG start."""
    with tifffile.TiffFile(io.BytesIO(data)) as tif:
        return min(tif.pages[0].dataoffsets)


def damaged_copies(data: bytes) -> dict[str, bytes]:
    """Truncated at 50 % and 90 %, cut at the first pixel (a header without pixels), pixels zeroed."""
    start = pixel_offset(data)
    return {
        "cut at 50 %": data[: len(data) // 2],
        "cut at 90 %": data[: len(data) * 9 // 10],
        "header without pixels": data[:start],
        "pixels zeroed": data[:start] + bytes(len(data) - start),
    }
