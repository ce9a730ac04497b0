"""``capture-agent import``: a scene from RAW files shot elsewhere — a bracket taken by hand, another body, an
earlier shoot — decoded and energy-normalised exactly as a live capture is (``capture_agent.frames``).

The files are grouped by the f-number they record (or the one given for each file where they record
none); the largest is the all-in-focus frame. A frame shot after the focus was driven (``--focus-step-frame
near|far FILE``) joins the scene as its focus-stepped frame (role ``focus_step``), which lets the solve tell the
sides of the focus apart. Each file is copied into the scene's ``raw/`` folder first, under a name of the import's
own making (never the user's file name); the originals are only read.

The scene is built in a private staging folder (``mkdtemp`` beside the destination: unique, 0700) and appears
by one rename once complete, under a lock on the destination's folder, never over anything: of imports racing
for one name exactly one publishes, and an import removes only the staging folder it made itself.
"""

from __future__ import annotations

import functools
import itertools
import os
import re
import shutil
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from capture_agent.capture import CaptureReport, Progress
from capture_agent.exif import RawFileError, check_given
from capture_agent.frames import (
    Notes,
    SceneSettings,
    Stated,
    Taken,
    assemble_scene,
    file_header,
    frame_entry,
    process_frame,
    raw_file_name,
    write_scene_folder,
)
from capture_agent.images import LINEAR, SRGB
from capture_agent.raw import DEFAULT_MAX_MEGAPIXELS
from capture_agent.realsense import DepthCapture
from capture_agent.rig import Rig
from capture_agent.spool import Spool
from defocus_common.calibration import read_calibration
from defocus_common.errors import InputError
from defocus_common.files import RAW_SUFFIXES, publish_dir, umask, write_atomic
from defocus_common.ids import SceneId
from defocus_common.scene import FOCUS_STEPS, read_scene

IMAGE_SUFFIXES = {SRGB: frozenset(".jpg .jpeg .png .tif .tiff".split()), LINEAR: frozenset(".png .tif .tiff".split())}
"""The image files a folder is searched for, per kind."""

RADIOMETRY = {"raw": "raw", SRGB: "srgb-approximate", LINEAR: "linear"}
"""What a scene's ``radiometry`` records for files of each kind."""


@dataclass(frozen=True)
class ImportOptions:
    """What the command line adds to the files. Per-file lists follow the order of :func:`find_files`; every
    value fills a gap only (a value the file records wins, and a disagreement is warned about), except the
    settings' focal length and pixel pitch, which replace the EXIF's nominal values when given.

    Attributes:
        settings: lens, sensor, working resolution and calibration (its ``radiometry`` follows ``kind``).
        kind: ``"raw"``, or ``"srgb"`` / ``"linear"`` for image files (``capture_agent.images``).
        f_numbers, exposures_s: one per file, None to leave to the files.
        iso: one ISO for all files.
        max_megapixels: the largest image a file may hold (checked from its header, before decoding).
        focus_step: the focus-stepped frame, if any: the direction the focus was driven before it and its file
            (last in the per-file lists).
    """

    settings: SceneSettings
    kind: str = "raw"
    f_numbers: tuple[float, ...] | None = None
    exposures_s: tuple[float, ...] | None = None
    iso: float | None = None
    max_megapixels: float = DEFAULT_MAX_MEGAPIXELS
    focus_step: tuple[str, Path] | None = None


def import_options(
    kind: str = "raw", *, rig: Rig | None = None, calibration_file: Path | None = None,
    focal_length_m: float | None = None, focus_distance_m: float | None = None,
    sensor_pixel_pitch_m: float | None = None, working_resolution: tuple[int, int] | None = None,
    f_numbers: tuple[float, ...] | None = None, exposures_s: tuple[float, ...] | None = None,
    iso: float | None = None, over_exif: bool = False, max_megapixels: float = DEFAULT_MAX_MEGAPIXELS,
    focus_step: tuple[str, Path] | None = None,
) -> ImportOptions:  # fmt: skip
    """The command line's values, then rig.toml's (``rig``) where they leave a gap; the calibration from
    ``calibration_file`` (rig-calib's rig.json), else the rig's. ``over_exif``: the focus, f-numbers, exposures
    and ISO given win over the files' EXIF (recorded as such) instead of filling its gaps. ``focus_step``:
    (``"near"`` or ``"far"``, file) for a frame shot after the focus was driven that way."""
    if focus_step is not None and focus_step[0] not in FOCUS_STEPS:
        raise InputError(f"--focus-step-frame: the direction must be one of {', '.join(FOCUS_STEPS)}, "
                         f"got {focus_step[0]!r}")  # fmt: skip
    for key, given in (("f_number", f_numbers), ("exposure_s", exposures_s), ("iso", iso),
                       ("focal_length_m", focal_length_m), ("focus_distance_m", focus_distance_m)):  # fmt: skip
        check_given(key, given)
    if calibration_file is not None:
        calibration = read_calibration(calibration_file)
    else:
        calibration = rig.calibration() if rig is not None else None

    def first(given: Any, from_rig: str) -> Any:
        return given or (getattr(rig.lens, from_rig) if rig is not None else None)

    settings = SceneSettings(
        focal_length_m=first(focal_length_m, "focal_length_m"),
        focus_distance_m=first(focus_distance_m, "focus_distance_m"),
        sensor_pixel_pitch_m=first(sensor_pixel_pitch_m, "pixel_pitch_m"),
        working_resolution=working_resolution or (rig.bracket.working_resolution if rig is not None else None),
        calibration=calibration,
        source="the command line",
        radiometry=RADIOMETRY[kind],
        over_exif=over_exif,
    )
    return ImportOptions(settings, kind, f_numbers, exposures_s, iso, max_megapixels=max_megapixels,
                         focus_step=focus_step)  # fmt: skip


def find_files(paths: Sequence[Path], kind: str = "raw", focus_step_file: Path | None = None) -> list[Path]:
    """The bracket's files to import: each path given, or a folder's files of ``kind`` (by suffix), sorted by
    name; ``focus_step_file`` (the focus-stepped frame, imported apart) is left out of a folder's files and refused
    among the files named."""
    suffixes = IMAGE_SUFFIXES.get(kind, RAW_SUFFIXES)
    kind = "RAW" if kind == "raw" else f"{kind} image"
    found: list[Path] = []
    for path in paths:
        if path.is_dir():
            inside = sorted(p for p in path.iterdir() if p.is_file() and p.suffix.lower() in suffixes
                            and not _same_file(p, focus_step_file))  # fmt: skip
            if not inside:
                raise FileNotFoundError(f"{path}: holds no {kind} files ({', '.join(sorted(suffixes))})")
            found.extend(inside)
        elif path.is_file():
            if _same_file(path, focus_step_file):
                raise InputError(f"{path}: is the --focus-step-frame; name it there only, not among the bracket")
            found.append(path)
        else:
            raise FileNotFoundError(f"{path}: no such file or folder")
    if len(found) < 2:
        raise InputError(f"a bracket needs at least two files (one per aperture); got {len(found)}")
    if len(set(p.resolve() for p in found)) != len(found):
        raise InputError("the same file was given twice")
    return found


def _same_file(a: Path, b: Path | None) -> bool:
    return b is not None and b.exists() and a.resolve() == b.resolve()


def _per_file(values: tuple[float, ...] | None, files: list[Path], flag: str) -> list[float | None]:
    if values is None:
        return [None] * len(files)
    if len(values) != len(files):
        order = ", ".join(p.name for p in files)
        raise InputError(f"{flag} needs one value per file, {len(files)} in this order: {order}; got {len(values)}")
    return list(values)


LENS_VALUES = (
    ("focus_distance_m", "focus distance", "--focus-m", "focus_distance_m"),
    ("focal_length_m", "focal length", "--focal-length-mm", "focal_length_m"),
    ("pixel_pitch_m", "sensor pixel pitch", "--pixel-pitch-um", "sensor_pixel_pitch_m"),
)
"""The lens and sensor values a scene needs from the AIF's EXIF or the settings: (EXIF key, label, flag,
:class:`SceneSettings` attribute)."""


def _refuse_missing(missing: dict[str, Any], files: list[Path]) -> None:
    """One error listing every value no file records and no flag gives, with the flag for each."""
    order = ",".join(p.name for p in files)
    per_file = {"f_number": ("f-number", "--f-numbers"), "exposure_s": ("exposure time", "--exposures-s in seconds")}
    asks = [
        f"the {label} of {', '.join(missing[key])} ({flag}, one per file in the order {order})"
        for key, (label, flag) in per_file.items()
        if missing[key]
    ]
    if missing["iso"]:
        asks.append(f"the ISO of {', '.join(missing['iso'])} (--iso, one for all files)")
    for key, label, flag, _setting in LENS_VALUES:
        if missing[key]:
            asks.append(f"the {label} ({flag}, or --rig rig.toml)")
    if asks:
        raise RawFileError("the files' EXIF lacks values the import needs; pass " + "; ".join(asks))


def _read(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a folder, not a file") from None


def plan_import(files: list[Path], options: ImportOptions) -> list[Taken]:
    """Read every file's header and order them as a bracket: all-in-focus (largest f-number) first, the
    focus-stepped frame (``options.focus_step``) last. Raises naming the file for an unreadable file, a missing
    f-number, two bracket files at one f-number, or a focus-stepped frame not at a blurred frame's aperture."""
    every = [*files, options.focus_step[1]] if options.focus_step is not None else list(files)
    f_numbers = _per_file(options.f_numbers, every, "--f-numbers")
    exposures = _per_file(options.exposures_s, every, "--exposures-s")
    over = options.settings.over_exif
    entries, missing = [], {"f_number": [], "exposure_s": [], "iso": []}
    for path, f_number, exposure in zip(every, f_numbers, exposures, strict=True):
        data = _read(path)
        header = file_header(data, str(path), options.kind, options.max_megapixels)
        for key, given in (("f_number", f_number), ("exposure_s", exposure), ("iso", options.iso)):
            if key in header.exif.implausible and given is None:
                raise RawFileError(header.exif.implausible[key])
            if getattr(header.exif, key) is None and given is None:
                missing[key].append(path.name)
        n = f_number if over and f_number is not None else header.exif.f_number or f_number
        stated = Stated(
            f_number, exposure, options.iso, "the command line", "pass --f-numbers, --exposures-s or --iso",
            record_key="given_on_command_line", wins=over,
        )  # fmt: skip
        entries.append((n, path, data, header, stated))
    stepped = entries.pop() if options.focus_step is not None else None
    entries.sort(key=lambda e: -(e[0] or 0.0))
    aif, settings = entries[0][3].exif, options.settings
    for key, _label, _flag, setting in LENS_VALUES:
        missing[key] = getattr(aif, key) is None and getattr(settings, setting) is None
        if missing[key] and key in aif.implausible:
            raise RawFileError(aif.implausible[key])
    _refuse_missing(missing, every)
    for (a, pa, *_), (b, pb, *_) in itertools.pairwise(entries):
        if abs(a - b) <= 1e-3 * a:
            raise RawFileError(f"{pa} and {pb} were both taken at f/{a:g}: import one file per aperture")
    if stepped is not None:
        _check_stepped_aperture(stepped[0], stepped[1], [e[0] for e in entries[1:]])
    bracket = []
    for i, (n, path, data, header, stated) in enumerate(entries):
        raw_file = raw_file_name(i + 1, n, stored_suffix(path))
        role = "aif" if i == 0 else "blurred"
        bracket.append(Taken(role, data, raw_file, str(path), stated, header=header, kind=options.kind,
                             label=str(path), max_megapixels=options.max_megapixels))  # fmt: skip
    if stepped is not None:
        n, path, data, header, stated = stepped
        direction = options.focus_step[0]
        raw_file = raw_file_name(len(bracket) + 1, n, stored_suffix(path), direction)
        bracket.append(Taken("focus_step", data, raw_file, str(path), stated, header=header, kind=options.kind,
                             label=str(path), max_megapixels=options.max_megapixels, focus_step=direction))  # fmt: skip
    return bracket


def _check_stepped_aperture(n: float, path: Path, blurred: list[float]) -> None:
    """The focus-stepped frame is shot at one of the bracket's blurred apertures: its defocus is then compared
    with a frame that differs from it in the focus alone."""
    if not any(abs(n - b) <= 1e-3 * b for b in blurred):
        shown = ", ".join(f"f/{b:g}" for b in blurred)
        raise RawFileError(f"{path}: the focus-stepped frame was taken at f/{n:g}; it must be taken at one of the "
                           f"bracket's blurred apertures ({shown})")  # fmt: skip


def stored_suffix(path: Path) -> str:
    """The suffix the copy in ``raw/`` gets: the file's own if it is a plain one (``.cr2``), else ``.bin``:
    a name the user chose (a suffix holding a newline or a terminal escape) never reaches a stored name."""
    suffix = path.suffix.lower()
    return suffix if re.fullmatch(r"\.[a-z0-9]{1,5}", suffix) else ".bin"


def import_into(
    folder: Path,
    files: list[Path],
    options: ImportOptions,
    name: str,
    scene_id: str,
    *,
    depth: DepthCapture | None = None,
    progress: Progress | None = None,
) -> CaptureReport:
    """Build one scene in ``folder`` (new or empty) from ``files``; returns its report."""
    notify: Callable[[str, int, int], None] = progress or (lambda stage, done, total: None)
    t0 = time.monotonic()
    bracket = plan_import(files, options)
    folder.mkdir(parents=True, exist_ok=True)
    if any(p.name != "raw" or any(p.iterdir()) for p in folder.iterdir()):
        raise FileExistsError(f"{folder} is not empty; an import never overwrites anything")
    (folder / "raw").mkdir(exist_ok=True)
    report = CaptureReport(scene_dir=folder, scene_id=scene_id)
    notes = Notes(report.warnings)
    if options.kind == SRGB:
        notes.warnings.append(
            "sRGB frames: linearised with the inverse sRGB curve; a camera's tone curve makes the energy balance "
            "between them approximate (RAW files are exact)"
        )
    frames = []
    for taken in bracket:
        write_atomic(folder / taken.raw_file, taken.data)
        frames.append(process_frame(taken, frames[0] if frames else None, options.settings.working_resolution, notes))
        notify("decode", len(frames), len(bracket))
    scene = assemble_scene(scene_id, name, options.settings, frames, depth, notes, agent_record={"imported": True})
    report.frames = [frame_entry(f) for f in frames]
    write_scene_folder(folder, scene, depth)
    report.timings["total_s"] = time.monotonic() - t0
    return report


def _staged(staging: Path, build: Callable[[Path], CaptureReport], publish: Callable[[Path], Path]) -> CaptureReport:
    """Build a scene in ``staging`` (a folder this import made), read it back whole, and ``publish`` it; on any
    failure (Ctrl-C included) remove ``staging`` — its RAW files are copies."""
    try:
        report = build(staging)
        read_scene(staging)
        os.chmod(staging, 0o777 & ~umask())  # what mkdir would give (mkdtemp's are 0700)
        report.scene_dir = publish(staging)
        return report
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


def import_to_folder(
    out: Path, files: list[Path], options: ImportOptions, name: str, *, depth: DepthCapture | None = None,
    progress: Progress | None = None,
) -> CaptureReport:  # fmt: skip
    """:func:`import_into` the new folder ``out``, which appears by one rename once the scene is complete."""
    if os.path.lexists(out):
        what = "a symlink" if out.is_symlink() else "already exists"
        raise FileExistsError(f"{out}: {what}; -o names a new scene folder")
    if not out.parent.is_dir():
        raise FileNotFoundError(f"{out.parent}: no such folder")
    scene_id = SceneId(out.name)
    build = functools.partial(import_into, files=files, options=options, name=name, scene_id=scene_id, depth=depth,
                              progress=progress)  # fmt: skip
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.importing-", dir=out.parent))

    def publish(folder: Path) -> Path:
        publish_dir(folder, out)
        return out

    return _staged(staging, build, publish)


def import_to_spool(
    spool: Spool,
    files: list[Path],
    options: ImportOptions,
    name: str,
    *,
    depth: DepthCapture | None = None,
    progress: Progress | None = None,
) -> CaptureReport:
    """:func:`import_into` a fresh folder of ``spool`` and queue it in pending/ for upload."""
    stepped = [options.focus_step[1]] if options.focus_step is not None else []
    spool.check_space(sum(p.stat().st_size for p in [*files, *stepped]) * 4)
    scene_id = spool.new_id(name)
    build = functools.partial(import_into, files=files, options=options, name=name, scene_id=scene_id, depth=depth,
                              progress=progress)  # fmt: skip
    return _staged(spool.begin(scene_id), build, spool.commit)
