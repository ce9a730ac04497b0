"""Write a raw Bayer mosaic as a DNG file (Adobe DNG 1.4 over TIFF, via tifffile) with its EXIF.

The EXIF fields a real body writes and the agent reads back — FNumber, ExposureTime, ISO,
FocalLength, SubjectDistance (the focus distance), DateTimeOriginal — sit in IFD 0 as TIFF/EP allows,
so rawpy (LibRaw) and exifread read them as they read a camera's.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from datetime import datetime
from fractions import Fraction

import numpy as np
import tifffile

from defocus_common.errors import InputError

CFA_RGGB = (0, 1, 1, 2)


@dataclass(frozen=True)
class DngExif:
    f_number: float
    exposure_s: float
    iso: int
    focal_length_m: float
    focus_distance_m: float | None
    taken_at: datetime
    pixel_pitch_m: float | None = None
    aperture_value: float | None = None
    """APEX Av = 2·log2(N) of the real stop, as bodies write it beside the marked FNumber (None: not written)."""
    shutter_speed_value: float | None = None
    """APEX Tv = −log2(t) of the real stop, beside the marked ExposureTime (None: not written)."""


def _rational(value: float, max_denominator: int = 100000) -> tuple[int, int]:
    fraction = Fraction(value).limit_denominator(max_denominator)
    return fraction.numerator, fraction.denominator


def write_dng(
    mosaic: np.ndarray,
    *,
    black_level: int,
    white_level: int,
    as_shot_neutral: tuple[float, float, float],
    exif: DngExif,
    make: str = "defocus-rig",
    model: str = "Simulated DSLR",
) -> bytes:
    """Encode an RGGB mosaic [H, W] uint16 as uncompressed DNG bytes."""
    raw = np.asarray(mosaic)
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise InputError(f"mosaic must be a 2-D uint16 array, got {raw.dtype} {list(raw.shape)}")
    neutral = [v for c in as_shot_neutral for v in _rational(c)]
    identity = [v for i in range(9) for v in ((10000, 10000) if i % 4 == 0 else (0, 10000))]
    tags = [
        (271, "s", 0, make, True),
        (272, "s", 0, model, True),
        (33421, "H", 2, (2, 2), True),  # CFARepeatPatternDim
        (33422, "B", 4, CFA_RGGB, True),  # CFAPattern
        (50706, "B", 4, (1, 4, 0, 0), True),  # DNGVersion
        (50707, "B", 4, (1, 1, 0, 0), True),  # DNGBackwardVersion
        (50708, "s", 0, f"{make} {model}", True),  # UniqueCameraModel
        (50713, "H", 2, (2, 2), True),  # BlackLevelRepeatDim
        (50714, "H", 4, (black_level,) * 4, True),  # BlackLevel
        (50717, "H", 1, white_level, True),  # WhiteLevel
        (50721, "2i", 9, identity, True),  # ColorMatrix1: the sensor's RGB is the scene's, up to white balance
        (50778, "H", 1, 21, True),  # CalibrationIlluminant1: D65
        (50728, "2I", 3, neutral, True),  # AsShotNeutral
        (33434, "2I", 1, _rational(exif.exposure_s, 1000000), True),  # ExposureTime
        (33437, "2I", 1, _rational(exif.f_number, 100), True),  # FNumber
        (34855, "H", 1, int(exif.iso), True),  # ISOSpeedRatings
        (36867, "s", 0, exif.taken_at.strftime("%Y:%m:%d %H:%M:%S"), True),  # DateTimeOriginal
        (37386, "2I", 1, _rational(exif.focal_length_m * 1000.0, 100), True),  # FocalLength, mm
    ]
    if exif.focus_distance_m is not None:
        tags.append((37382, "2I", 1, _rational(exif.focus_distance_m, 1000), True))  # SubjectDistance, m
    if exif.aperture_value is not None:
        tags.append((37378, "2I", 1, _rational(exif.aperture_value, 1000), True))  # ApertureValue (APEX)
    if exif.shutter_speed_value is not None:
        tags.append((37377, "2i", 1, _rational(exif.shutter_speed_value, 1000), True))  # ShutterSpeedValue (APEX)
    if exif.pixel_pitch_m is not None:  # as bodies write it: pixels per centimetre of the sensor
        per_cm = _rational(0.01 / exif.pixel_pitch_m, 1000)
        tags += [(41486, "2I", 1, per_cm, True), (41487, "2I", 1, per_cm, True), (41488, "H", 1, 3, True)]
    buffer = io.BytesIO()
    tifffile.imwrite(
        buffer,
        raw,
        photometric=32803,
        compression=None,
        subfiletype=0,
        metadata=None,
        software="defocus-rig simulator",
        extratags=tags,
    )
    return buffer.getvalue()
