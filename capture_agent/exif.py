"""The exposure a RAW file says it was taken with, read from its EXIF (exifread), with LibRaw's reading
of the maker notes for what the EXIF lacks.

These values — not the planned ones — drive energy normalisation and go into the scene. Bodies differ:
CRW files carry no EXIF block at all (LibRaw reads their CIFF records), Magic Lantern DNGs write
zeros, Panasonic RW2 keeps ISO in its own tag and Nikon in the maker note. Every value is read where
it exists and is None otherwise; the caller fills gaps from what the camera reported or the user said.
"""

from __future__ import annotations

import io
import logging
import math
from collections.abc import Iterable
from dataclasses import dataclass, field

import exifread

from defocus_common.errors import InputError

# exifread reports what it cannot parse through logging ("PNG file does not have exif data."); the
# reader below turns what matters into one message of its own.
logging.getLogger("exifread").setLevel(logging.CRITICAL)


class RawFileError(InputError):
    """A RAW file could not be decoded, or its EXIF lacks or breaks a field; the message names the file."""


@dataclass(frozen=True)
class ShotExif:
    """What a RAW file reports. Distances in metres, time in seconds; None where the file does not say.

    ``sources`` names where each value came from: ``"exif"``, ``"maker note"`` or ``"libraw"``.
    """

    f_number: float | None
    exposure_s: float | None
    iso: float | None
    focal_length_m: float | None
    focus_distance_m: float | None
    taken_at: str | None
    camera: str
    pixel_pitch_m: float | None = None
    sources: dict[str, str] = field(default_factory=dict)
    implausible: dict[str, str] = field(default_factory=dict)
    """Values the file records outside :data:`PLAUSIBLE` (read as None): key → the message refusing it,
    raised where no other source gives the value."""
    apex_f_number: float | None = None
    """The real stop's f-number, 2^(Av/2) from APEX ApertureValue, where the file records one within a sixth of a stop
    of its FNumber (bodies mark stops rounded: FNumber 22 is the real 2^4.5 = 22.63)."""
    apex_exposure_s: float | None = None
    """The real stop's exposure time, 2^(−Tv) from APEX ShutterSpeedValue, where within a sixth of a stop of its
    ExposureTime (1/30 is the real 1/32)."""


PLAUSIBLE = {
    "f_number": ("FNumber", 0.5, 256.0, "f/{:g}", "--f-numbers"),
    "exposure_s": ("ExposureTime", 1e-6, 86400.0, "{:g} s", "--exposures-s"),
    "iso": ("ISOSpeedRatings", 1.0, 10_000_000.0, "ISO {:g}", "--iso"),
    "focal_length_m": ("FocalLength", 0.5, 5000.0, "{:g} mm", "--focal-length-mm"),  # checked in mm, as recorded
    "focus_distance_m": ("SubjectDistance", 0.01, 1e5, "{:g} m", "--focus-m"),
}
"""Bounds no real exposure leaves, per value: (EXIF tag, low, high, how to print one, the flag that replaces it).
A value outside them is a damaged or forged file, not a reading."""


def implausible(key: str, value: float, name: str, source: str = "EXIF") -> str | None:
    """None if ``value`` lies within :data:`PLAUSIBLE`; otherwise the message that refuses it, naming the
    file, the field, the bounds and the flag that gives the value instead."""
    tag, low, high, shown, flag = PLAUSIBLE[key]
    if low <= value <= high:
        return None
    return (
        f"{name}: {source} {tag} is {shown.format(value)}, outside the plausible {shown.format(low)} to "
        f"{shown.format(high)}: the file is damaged; give the value with {flag}"
    )


def check_given(key: str, values: Iterable[float] | float | None) -> None:
    """Refuse a value given on the command line (``key`` of :data:`PLAUSIBLE`, in metres where it is a length)
    outside the bounds a file's EXIF is held to, naming the flag and the bounds."""
    _tag, low, high, shown, flag = PLAUSIBLE[key]
    scale = 1000.0 if key == "focal_length_m" else 1.0  # the bounds are in mm, as EXIF records it
    for value in [] if values is None else [values] if isinstance(values, int | float) else values:
        if not low <= value * scale <= high:
            raise InputError(f"{flag}: {shown.format(value * scale)} is outside the plausible {shown.format(low)} "
                             f"to {shown.format(high)}")  # fmt: skip


@dataclass(frozen=True)
class LibRawReading:
    """The values LibRaw parsed from the file's own records (maker notes, CIFF); 0 where it has none."""

    f_number: float = 0.0
    exposure_s: float = 0.0
    iso: float = 0.0
    focal_length_mm: float = 0.0
    camera: str = ""


# Standard EXIF lives in the EXIF sub-IFD of camera files and in IFD 0 of TIFF/EP-style DNGs.
_PREFIXES = ("EXIF", "Image")


def _tag(tags: dict, name: str):
    for prefix in _PREFIXES:
        value = tags.get(f"{prefix} {name}")
        if value is not None:
            return value
    return None


def _tag_float(tag) -> float:
    """A tag's first value as a float (a rational divided out); ZeroDivisionError for 0/0, IndexError, ValueError or
    TypeError for what is not a number."""
    value = tag.values[0] if isinstance(tag.values, (list, tuple)) else tag.values
    return float(value.num) / float(value.den) if hasattr(value, "den") else float(value)


def _number(tags: dict, name: str, where: str) -> float | None:
    """The tag's value if it is a finite number > 0; None if missing or 0 (unknown); raises if not a number."""
    tag = _tag(tags, name)
    if tag is None:
        return None
    try:
        number = _tag_float(tag)
    except ZeroDivisionError:
        return None  # 0/0: the body did not know
    except (IndexError, ValueError, TypeError):
        raise RawFileError(f"{where}: EXIF {name} is not a number ({tag.printable!r})") from None
    return number if math.isfinite(number) and number > 0 else None


APEX_TOLERANCE_STOPS = 1.0 / 6.0
"""An APEX value further than this from the marked one (in stops) is not its real stop: it is left unused."""


def _apex(tags: dict, name: str, marked: float | None, to_value, stops_per_doubling: float) -> float | None:
    """The value an APEX tag (``name``) gives through ``to_value``, where it is there, not 0 (unknown), finite and
    within APEX_TOLERANCE_STOPS of ``marked``; ``stops_per_doubling``: 2 for an f-number, 1 for a time."""
    tag = _tag(tags, name)
    if tag is None or marked is None:
        return None
    try:
        apex = _tag_float(tag)
    except (ZeroDivisionError, IndexError, ValueError, TypeError):
        return None  # an APEX value is a refinement: one that cannot be read is left out, not refused
    if apex == 0.0 or not math.isfinite(apex) or abs(apex) > 64:
        return None
    real = to_value(apex)
    return real if abs(math.log2(real / marked)) * stops_per_doubling <= APEX_TOLERANCE_STOPS + 1e-9 else None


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


_FOCAL_PLANE_UNITS_M = {1: 0.0254, 2: 0.0254, 3: 0.01, 4: 0.001, 5: 1e-6}


def _focal_plane_pitch_m(tags: dict, where: str) -> float | None:
    """Pixel pitch from FocalPlaneXResolution (pixels per unit of FocalPlaneResolutionUnit), where written."""
    resolution = _number(tags, "FocalPlaneXResolution", where)
    unit = _tag(tags, "FocalPlaneResolutionUnit")
    try:
        metres = _FOCAL_PLANE_UNITS_M.get(int(unit.values[0]) if unit is not None else 2)
    except (TypeError, ValueError, IndexError):
        metres = None
    if resolution is None or metres is None:
        return None
    pitch = metres / resolution
    return pitch if 0.3e-6 < pitch < 50e-6 else None


def _camera_name(make, model) -> str:
    make_s = "" if make is None else str(make.printable).strip()
    model_s = "" if model is None else str(model.printable).strip()
    if make_s and model_s.lower().startswith(make_s.lower()):
        return model_s  # "Canon" + "Canon EOS Kiss X4"
    return " ".join(v for v in (make_s, model_s) if v)


def _apex_default(libraw: LibRawReading) -> bool:
    """LibRaw derives f-number and shutter from APEX values; APEX 0 gives exactly f/1 and 1 s — no reading."""
    return libraw.f_number == 1.0 and libraw.exposure_s == 1.0


def read_exif(data: bytes, *, name: str = "RAW file", libraw: LibRawReading | None = None) -> ShotExif:
    """Read the exposure of a RAW file's bytes, EXIF first, then ``libraw`` for what EXIF lacks.

    Raises :class:`RawFileError` naming the file (``name``) when it holds no EXIF and LibRaw read nothing
    from it, or a tag holds something that is not a number.
    """
    libraw = libraw or LibRawReading()
    try:
        tags = exifread.process_file(io.BytesIO(data), details=True) or {}
    except Exception:  # exifread raises a variety of types on damaged or EXIF-less files
        tags = {}
    if not tags and libraw == LibRawReading():
        raise RawFileError(f"{name}: holds no EXIF and LibRaw found no exposure in it (is it a RAW file?)")
    sources: dict[str, str] = {}
    refused: dict[str, str] = {}

    def plausible(key: str, value: float, source: str, said: str) -> float | None:
        """``value`` (its ``source`` recorded) if plausible, else None with the refusal in ``refused``."""
        message = implausible(key, value, name, said)
        if message is not None:
            refused[key] = message
            return None
        sources[key] = source
        return value

    def pick(key: str, exif_value: float | None, fallback: float) -> float | None:
        if exif_value is not None:
            return plausible(key, exif_value, "exif", "EXIF")
        if fallback > 0 and math.isfinite(fallback):
            return plausible(key, fallback, "libraw", "the maker note's")
        return None

    trusted = not _apex_default(libraw)
    f_number = pick("f_number", _number(tags, "FNumber", name), libraw.f_number if trusted else 0.0)
    exposure = pick("exposure_s", _number(tags, "ExposureTime", name), libraw.exposure_s if trusted else 0.0)
    iso = pick("iso", _number(tags, "ISOSpeedRatings", name), libraw.iso)
    focal_mm = pick("focal_length_m", _number(tags, "FocalLength", name), libraw.focal_length_mm)
    focus = _number(tags, "SubjectDistance", name)
    if focus is not None and focus >= 2**32 - 1:
        focus = None  # 0xFFFFFFFF: infinity, by the EXIF standard
    if focus is not None:
        focus = plausible("focus_distance_m", focus, "exif", "EXIF")
    elif (focus := _canon_focus_distance_m(tags)) is not None:
        sources["focus_distance_m"] = "maker note"
    taken = _tag(tags, "DateTimeOriginal")
    taken_at = None if taken is None or not str(taken.printable).strip() else str(taken.printable).strip()
    make, model = tags.get("Image Make"), tags.get("Image Model")
    camera = _camera_name(make, model) or libraw.camera
    return ShotExif(
        f_number=f_number,
        exposure_s=exposure,
        iso=iso,
        focal_length_m=None if focal_mm is None else focal_mm / 1000.0,
        focus_distance_m=focus,
        taken_at=taken_at,
        camera=camera,
        pixel_pitch_m=_focal_plane_pitch_m(tags, name),
        sources=sources,
        implausible=refused,
        apex_f_number=_apex(tags, "ApertureValue", f_number, lambda av: 2.0 ** (av / 2.0), 2.0),
        apex_exposure_s=_apex(tags, "ShutterSpeedValue", exposure, lambda tv: 2.0**-tv, 1.0),
    )
