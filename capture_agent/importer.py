"""``capture-agent import``: a scene from RAW files shot elsewhere — a bracket taken by hand, another body, an
earlier shoot — decoded and energy-normalised exactly as a live capture is (``capture_agent.frames``).

The files are grouped by the f-number they record (or the one given for each file where they record
none); the largest is the all-in-focus frame. Each file is copied into the scene's ``raw/`` folder
first; the originals are only read.
"""

from __future__ import annotations

import functools
import itertools
import os
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from capture_agent.capture import CaptureReport, Progress
from capture_agent.exif import RawFileError
from capture_agent.frames import Notes, SceneSettings, Stated, Taken, assemble_scene, process_frame, write_scene_folder
from capture_agent.raw import read_header
from capture_agent.realsense import DepthCapture
from capture_agent.spool import Spool
from capture_agent.srgb import read_srgb_header
from defocus_common.errors import InputError
from defocus_common.files import fsync_dir, write_atomic
from defocus_common.ids import SceneId

RAW_SUFFIXES = frozenset(
    ".dng .cr2 .cr3 .crw .nef .nrw .arw .srf .sr2 .rw2 .raf .orf .pef .srw .gpr .3fr .iiq .erf .mef .mos .kdc .dcr "
    ".x3f .rwl .raw".split()
)
SRGB_SUFFIXES = frozenset(".jpg .jpeg .png .tif .tiff".split())


SRGB_RADIOMETRY = "srgb-approximate"


@dataclass(frozen=True)
class ImportOptions:
    """What the command line adds to the files. Per-file lists follow the order of :func:`find_files`; every
    value fills a gap only (a value the file records wins, and a disagreement is warned about), except the
    settings' focal length and pixel pitch, which replace the EXIF's nominal values when given.

    Attributes:
        settings: lens, sensor, working resolution and calibration (``radiometry`` ``"srgb-approximate"``
            for 8-bit sRGB JPEG/PNG/TIFF files instead of RAW).
        f_numbers, exposures_s: one per file, None to leave to the files.
        iso: one ISO for all files.
    """

    settings: SceneSettings
    f_numbers: tuple[float, ...] | None = None
    exposures_s: tuple[float, ...] | None = None
    iso: float | None = None

    @property
    def srgb(self) -> bool:
        return self.settings.radiometry == SRGB_RADIOMETRY


def find_files(paths: Sequence[Path], srgb: bool = False) -> list[Path]:
    """The files to import: each path given, or a folder's RAW (or, with ``srgb``, image) files, sorted by name."""
    suffixes = SRGB_SUFFIXES if srgb else RAW_SUFFIXES
    kind = "image" if srgb else "RAW"
    found: list[Path] = []
    for path in paths:
        if path.is_dir():
            inside = sorted(p for p in path.iterdir() if p.is_file() and p.suffix.lower() in suffixes)
            if not inside:
                raise FileNotFoundError(f"{path}: holds no {kind} files ({', '.join(sorted(suffixes))})")
            found.extend(inside)
        elif path.is_file():
            found.append(path)
        else:
            raise FileNotFoundError(f"{path}: no such file or folder")
    if len(found) < 2:
        raise InputError(f"a bracket needs at least two files (one per aperture); got {len(found)}")
    if len(set(p.resolve() for p in found)) != len(found):
        raise InputError("the same file was given twice")
    return found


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
    """Read every file's header and order them as a bracket: all-in-focus (largest f-number) first.
    Raises naming the file for an unreadable file, a missing f-number, or two files at one f-number."""
    f_numbers = _per_file(options.f_numbers, files, "--f-numbers")
    exposures = _per_file(options.exposures_s, files, "--exposures-s")
    reader = read_srgb_header if options.srgb else read_header
    over = options.settings.over_exif
    entries, missing = [], {"f_number": [], "exposure_s": [], "iso": []}
    for path, f_number, exposure in zip(files, f_numbers, exposures, strict=True):
        data = _read(path)
        header = reader(data, str(path))
        for key, given in (("f_number", f_number), ("exposure_s", exposure), ("iso", options.iso)):
            if getattr(header.exif, key) is None and given is None:
                missing[key].append(path.name)
        n = f_number if over and f_number is not None else header.exif.f_number or f_number
        stated = Stated(
            f_number, exposure, options.iso, "the command line", "pass --f-numbers, --exposures-s or --iso",
            record_key="given_on_command_line", wins=over,
        )  # fmt: skip
        entries.append((n, path, data, header, stated))
    entries.sort(key=lambda e: -(e[0] or 0.0))
    aif, settings = entries[0][3].exif, options.settings
    for key, _label, _flag, setting in LENS_VALUES:
        missing[key] = getattr(aif, key) is None and getattr(settings, setting) is None
    _refuse_missing(missing, files)
    for (a, pa, *_), (b, pb, *_) in itertools.pairwise(entries):
        if abs(a - b) <= 1e-3 * a:
            raise RawFileError(f"{pa} and {pb} were both taken at f/{a:g}: import one file per aperture")
    kind = "srgb" if options.srgb else "raw"
    bracket = []
    for i, (n, path, data, header, stated) in enumerate(entries):
        raw_file = f"raw/{i + 1:02d}_f{n:g}{path.suffix.lower()}"
        role = "aif" if i == 0 else "blurred"
        bracket.append(Taken(role, data, raw_file, str(path), stated, header=header, kind=kind, label=str(path)))
    return bracket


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
    if options.srgb:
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
    write_scene_folder(folder, scene, depth)
    report.timings["total_s"] = time.monotonic() - t0
    return report


def _staged(staging: Path, build: Callable[[Path], CaptureReport]) -> CaptureReport:
    """Build a scene in ``staging``; on any failure (Ctrl-C included) remove it — its RAW files are copies."""
    try:
        return build(staging)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


def import_to_folder(
    out: Path, files: list[Path], options: ImportOptions, name: str, *, depth: DepthCapture | None = None,
    progress: Progress | None = None,
) -> CaptureReport:  # fmt: skip
    """:func:`import_into` the new folder ``out``, which appears by one rename once the scene is complete."""
    if out.exists():
        raise FileExistsError(f"{out}: already exists; -o names a new scene folder")
    if not out.parent.is_dir():
        raise FileNotFoundError(f"{out.parent}: no such folder")
    scene_id = SceneId(out.name)
    staging = out.parent / f".{out.name}.importing"
    shutil.rmtree(staging, ignore_errors=True)  # an import interrupted before: copies only
    build = functools.partial(import_into, files=files, options=options, name=name, scene_id=scene_id, depth=depth,
                              progress=progress)  # fmt: skip
    report = _staged(staging, build)
    os.rename(staging, out)
    fsync_dir(out.parent)
    report.scene_dir = out
    return report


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
    spool.check_space(sum(p.stat().st_size for p in files) * 4)
    scene_id = spool.new_id(name)
    build = functools.partial(import_into, files=files, options=options, name=name, scene_id=scene_id, depth=depth,
                              progress=progress)  # fmt: skip
    report = _staged(spool.begin(scene_id), build)
    report.scene_dir = spool.commit(report.scene_dir)
    return report
