"""The exposure a RAW file says it was taken with, read from its EXIF (exifread).

These values — not the planned ones — drive energy normalisation and go into the scene.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass

import exifread


class RawFileError(ValueError):
    """A RAW file could not be decoded, or its EXIF lacks or breaks a field; the message names it."""


@dataclass(frozen=True)
class ShotExif:
    """What a RAW file's EXIF reports. Distances in metres, time in seconds."""

    f_number: float
    exposure_s: float
    iso: float
    focal_length_m: float
    focus_distance_m: float | None
    taken_at: str | None
    camera: str


# Standard EXIF lives in the EXIF sub-IFD of camera files and in IFD 0 of TIFF/EP-style DNGs.
_PREFIXES = ("EXIF", "Image")


def _tag(tags: dict, name: str):
    for prefix in _PREFIXES:
        value = tags.get(f"{prefix} {name}")
        if value is not None:
            return value
    return None


def _number(tags: dict, name: str, *, required: bool = True) -> float | None:
    tag = _tag(tags, name)
    if tag is None:
        if required:
            raise RawFileError(f"RAW EXIF: {name} is missing")
        return None
    try:
        value = tag.values[0] if isinstance(tag.values, (list, tuple)) else tag.values
        number = float(value.num) / float(value.den) if hasattr(value, "den") else float(value)
    except (IndexError, ValueError, TypeError, ZeroDivisionError):
        raise RawFileError(f"RAW EXIF: {name} is not a number ({tag.printable!r})") from None
    if not math.isfinite(number) or number <= 0:
        if required:
            raise RawFileError(f"RAW EXIF: {name} must be > 0, got {number}")
        return None
    return number


def _canon_focus_distance_m(tags: dict) -> float | None:
    """Canon bodies record the focus distance in their maker notes (ShotInfo SubjectDistance, centimetres;
    exifread decodes it as "MakerNote SubjectDistance"). 0 and 65535 mean unknown or infinity."""
    tag = tags.get("MakerNote SubjectDistance")
    if tag is None:
        return None
    try:
        value = float(str(tag.printable).split()[0])
    except (ValueError, IndexError):
        return None
    return value / 100.0 if 0 < value < 65535 else None


def read_exif(data: bytes) -> ShotExif:
    """Read the exposure of a RAW file's bytes. Raises :class:`RawFileError` naming a missing or bad field."""
    try:
        tags = exifread.process_file(io.BytesIO(data), details=True)
    except Exception as error:  # exifread raises a variety of types on damaged files
        raise RawFileError(f"RAW EXIF could not be parsed: {error}") from None
    if not tags:
        raise RawFileError("RAW file holds no EXIF (is it a RAW/DNG file?)")
    focal_mm = _number(tags, "FocalLength")
    focus = _number(tags, "SubjectDistance", required=False) or _canon_focus_distance_m(tags)
    taken = _tag(tags, "DateTimeOriginal")
    make, model = tags.get("Image Make"), tags.get("Image Model")
    return ShotExif(
        f_number=_number(tags, "FNumber"),
        exposure_s=_number(tags, "ExposureTime"),
        iso=_number(tags, "ISOSpeedRatings"),
        focal_length_m=focal_mm / 1000.0,
        focus_distance_m=focus,
        taken_at=None if taken is None else str(taken.printable),
        camera=" ".join(str(t.printable).strip() for t in (make, model) if t is not None),
    )
