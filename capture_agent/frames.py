"""From RAW files to a scene: decode each frame, settle its exposure, energy-normalise it to the all-in-focus
frame, and assemble ``scene.json``. Shared by a live capture and by ``import`` of files shot elsewhere.

A value the file records wins; a value stated outside it (what the camera reported after setting, or
what the user passed on the command line) fills a gap, and a disagreement is warned about. The
frames of one scene must come from one body, one focal length, one focus distance and one ISO.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from capture_agent import __version__
from capture_agent.exif import RawFileError, ShotExif
from capture_agent.images import decode_image, read_image_header
from capture_agent.raw import DEFAULT_MAX_MEGAPIXELS, LinearFrame, RawHeader, decode_raw, read_header
from capture_agent.realsense import DepthCapture
from defocus_common.calibration import RigCalibration
from defocus_common.energy import energy_factor, energy_normalise
from defocus_common.errors import InputError
from defocus_common.files import write_atomic
from defocus_common.scene import FrameInfo, LensInfo, RealSenseInfo, Scene, SceneInfo, check_frame_values, write_scene

SATURATED_LIMIT = 0.005
"""A frame with more than this fraction of saturated pixels is flagged."""
UNDEREXPOSED_LEVEL = 0.02
"""A frame whose 99th-percentile level (before normalisation, 1 = white) is below this is flagged."""
FOCAL_TOLERANCE = 0.01
FOCUS_TOLERANCE = 0.05


@dataclass(frozen=True)
class Stated:
    """Exposure values stated outside the file, None where unknown.

    Attributes:
        by: who stated them, for messages: ``"the camera"``, ``"the command line"``.
        hint: what to do when a value is missing everywhere, e.g. ``"pass --iso"``.
        record_key: the key under which a frame's record in ``scene.json`` keeps them.
        wins: the stated values win over the file's (a person who knows the EXIF is wrong), recorded as such.
    """

    f_number: float | None
    exposure_s: float | None
    iso: float | None
    by: str
    hint: str = ""
    record_key: str = "stated"
    wins: bool = False


def file_header(data: bytes, name: str, kind: str, max_megapixels: float = DEFAULT_MAX_MEGAPIXELS) -> RawHeader:
    """The header of a file of ``kind`` (``"raw"``, ``"srgb"``, ``"linear"``), nothing decoded past it."""
    if kind == "raw":
        return read_header(data, name, max_megapixels)
    return read_image_header(data, name, kind, max_megapixels)


@dataclass(frozen=True)
class Taken:
    """One RAW file, already on disk in the scene's ``raw/`` folder.

    Attributes:
        role: ``"aif"`` (the first frame, the largest f-number), ``"blurred"``, or ``"focus_step"`` (after the focus
            was driven ``focus_step``).
        raw_file: its path relative to the scene folder.
        source_file: where it came from (the camera's file name, or the imported file's path).
        planned: the bracket's plan for it (JSON-ready), None for imported files.
        header: its header when already read (import reads every header to group the files).
        kind: ``"raw"``, or an image file's kind, ``"srgb"`` or ``"linear"`` (``capture_agent.images``).
        label: what messages call it, where not ``raw_file``.
        max_megapixels: the largest image it may decode to.
    """

    role: str
    data: bytes
    raw_file: str
    source_file: str
    stated: Stated
    planned: dict[str, Any] | None = None
    header: RawHeader | None = None
    kind: str = "raw"
    label: str = ""
    max_megapixels: float = DEFAULT_MAX_MEGAPIXELS
    focus_step: str | None = None
    """Role ``focus_step``: the direction the focus was driven before it ("near" or "far")."""

    @property
    def shown(self) -> str:
        """What messages call the file: ``label`` (the user's path, for imports), else ``raw_file``."""
        return self.label or self.raw_file

    def read_header(self) -> RawHeader:
        """Its header: exposure, white balance, size (as already read, where it was)."""
        return self.header or file_header(self.data, self.shown, self.kind, self.max_megapixels)

    def decode(self, white_balance: tuple[float, float, float], working_size: tuple[int, int] | None) -> LinearFrame:
        """Its pixels as linear RGB at ``working_size`` (white balance applies to RAW files only)."""
        if self.kind == "raw":
            return decode_raw(
                self.data, white_balance, working_size, name=self.shown, max_megapixels=self.max_megapixels
            )
        return decode_image(self.data, self.kind, working_size, self.shown, self.max_megapixels)


@dataclass(frozen=True)
class SceneSettings:
    """The lens and sensor as the rig file or the command line gives them; ``source`` names which. ``over_exif``:
    the focus distance given here wins over the files' (recorded as such), else the files' wins."""

    focal_length_m: float | None
    focus_distance_m: float | None
    sensor_pixel_pitch_m: float | None
    working_resolution: tuple[int, int] | None
    calibration: RigCalibration | None
    source: str
    radiometry: str = "raw"
    over_exif: bool = False


@dataclass(frozen=True)
class Frame:
    """One decoded, energy-normalised frame and what the scene records about it."""

    taken: Taken
    exif: ShotExif
    f_number: float
    exposure_s: float
    iso: float
    white_balance: tuple[float, float, float]
    linear: LinearFrame
    rgb: np.ndarray
    energy_factor: float
    record: dict[str, Any]


@dataclass
class Notes:
    """Warnings for a person to read, collected while a scene is built."""

    warnings: list[str] = field(default_factory=list)


_LABELS = {"f_number": ("f-number", "FNumber"), "exposure_s": ("exposure time", "ExposureTime"),
           "iso": ("ISO", "ISOSpeedRatings")}  # fmt: skip


def _close(a: float, b: float, rel: float) -> bool:
    return abs(a - b) <= rel * max(abs(a), abs(b))


def settle_exposure(exif: ShotExif, stated: Stated, where: str, warnings: list[str]) -> dict[str, Any]:
    """The frame's f-number, exposure time and ISO, and where each came from (``sources``)."""
    values: dict[str, Any] = {"sources": {}}
    disagree = []
    for key, (label, tag) in _LABELS.items():
        recorded, said = getattr(exif, key), getattr(stated, key)
        if recorded is None and said is None:
            hint = f"; {stated.hint}" if stated.hint else ""
            raise RawFileError(f"{where}: records no {label} (EXIF {tag} missing or 0) and {stated.by} gave none{hint}")
        if recorded is None:
            values[key], values["sources"][key] = said, stated.by
            continue
        if stated.wins and said is not None:
            values[key], values["sources"][key] = said, f"{stated.by}, over the file's {recorded:.4g}"
            continue
        values[key], values["sources"][key] = recorded, exif.sources.get(key, "exif")
        if said is not None and not _close(recorded, said, 1e-3):
            disagree.append(f"{label} {recorded:.4g} (file) vs {said:.4g}")
    if disagree:
        warnings.append(
            f"{where}: {stated.by} disagrees with the file: {', '.join(disagree)}; the file's values are used "
            "(--override-exif uses the command line's)"
        )
    return values


def energy_stop(exif: ShotExif, exposure: dict[str, Any]) -> dict[str, Any]:
    """The f-number and exposure time the frame's energy is normalised with, and ``source``: the real stop where the
    file's APEX values give it for the values it records (``"apex"``), else the settled ones (``"marked"``: the file's
    rounded FNumber and ExposureTime, or what a user gave instead)."""
    # settled from the file (its EXIF or LibRaw's reading), the values are the ones the APEX values were checked against
    from_file = {exposure["sources"].get(key) for key in ("f_number", "exposure_s")} <= {"exif", "libraw"}
    if not from_file or exif.apex_f_number is None or exif.apex_exposure_s is None:
        return {"f_number": exposure["f_number"], "exposure_s": exposure["exposure_s"], "source": "marked"}
    return {"f_number": exif.apex_f_number, "exposure_s": exif.apex_exposure_s, "source": "apex"}


def _same_shoot(header: RawHeader, aif: Frame, where: str, refocused: bool = False) -> None:
    """RawFileError unless the file comes from the AIF's body, mode and lens (and, unless ``refocused``, its focus)."""
    first, exif = aif.exif, header.exif
    if exif.camera and first.camera and exif.camera != first.camera:
        raise RawFileError(f"{where}: taken with {exif.camera}, but {aif.taken.shown} with {first.camera}")
    if header.sensor_size != aif.linear.sensor_size:
        w, h = header.sensor_size
        raise RawFileError(
            f"{where}: is {w}×{h} pixels, {aif.taken.shown} is "
            f"{aif.linear.sensor_size[0]}×{aif.linear.sensor_size[1]}: the frames must come from one body and mode"
        )
    checked = [("focal_length_m", "focal length", FOCAL_TOLERANCE)]
    if not refocused:
        checked.append(("focus_distance_m", "focus distance", FOCUS_TOLERANCE))
    for key, label, rel in checked:
        a, b = getattr(exif, key), getattr(first, key)
        if a is not None and b is not None and not _close(a, b, rel):
            raise RawFileError(
                f"{where}: {label} {a:.4g} m, {aif.taken.shown} {b:.4g} m: a bracket is taken without touching the lens"
            )


def process_frame(taken: Taken, aif: Frame | None, working_resolution: tuple[int, int] | None, notes: Notes) -> Frame:
    """Decode one RAW file and normalise it to the all-in-focus frame ``aif`` (None for the AIF itself,
    whose white balance then becomes the scene's)."""
    where = taken.shown
    header = taken.read_header()
    if aif is not None:
        _same_shoot(header, aif, where, refocused=taken.role == "focus_step")
    exposure = settle_exposure(header.exif, taken.stated, where, notes.warnings)
    if aif is not None and not _close(exposure["iso"], aif.iso, 1e-3):
        raise RawFileError(
            f"{where}: ISO {exposure['iso']:g}, {aif.taken.shown} ISO {aif.iso:g}: a bracket keeps one ISO "
            "(energy balance compares exposure time and aperture only)"
        )
    white_balance = header.white_balance if aif is None else aif.white_balance
    if aif is None and header.white_balance_source != "as shot":
        notes.warnings.append(
            f"{where}: its as-shot white balance is unusable; using the body's {header.white_balance_source} balance"
        )
    linear = taken.decode(white_balance, working_resolution)
    check_frame_values(linear.rgb, f"frame {where}")
    f_number, exposure_s = exposure["f_number"], exposure["exposure_s"]
    stop = energy_stop(header.exif, exposure)
    if aif is None:
        rgb, factor = linear.rgb, 1.0
    else:
        first = aif.record["energy_stop"]
        rgb = energy_normalise(linear.rgb, stop["exposure_s"], stop["f_number"], first["exposure_s"], first["f_number"])
        factor = energy_factor(stop["exposure_s"], stop["f_number"], first["exposure_s"], first["f_number"])
    saturated = float(linear.saturated.mean())
    level = float(np.percentile(linear.rgb[::2, ::2], 99))
    flags = []
    if saturated > SATURATED_LIMIT:
        flags.append("saturated")
        notes.warnings.append(f"f/{f_number:g}: {100 * saturated:.1f} % of pixels saturated; shorten the exposure")
    if level < UNDEREXPOSED_LEVEL:
        flags.append("underexposed")
        notes.warnings.append(
            f"f/{f_number:g}: badly underexposed (99th percentile {level:.3f} of white); lengthen the exposure"
        )
    record = {
        "file": f"{taken.role}_f{f_number:g}.npy",
        "raw_file": taken.raw_file,
        "source_file": taken.source_file,
        "planned": taken.planned,
        taken.stated.record_key: {"f_number": taken.stated.f_number, "exposure_s": taken.stated.exposure_s,
                                  "iso": taken.stated.iso},
        "exif": asdict(header.exif),
        "exposure_sources": exposure["sources"],
        "energy_stop": stop,
        "saturated_fraction": saturated,
        "level_p99": level,
        "flags": flags,
    }  # fmt: skip
    return Frame(taken, header.exif, f_number, exposure_s, exposure["iso"], white_balance, linear, rgb, factor, record)


def raw_file_name(number: int, f_number: float, suffix: str, focus_step: str | None = None) -> str:
    """Where a scene keeps its ``number``-th RAW file (from 1): ``raw/02_f8.cr2``, or for a focus-stepped frame
    ``raw/04_f4_focus-near.cr2``."""
    return f"raw/{number:02d}_f{f_number:g}{f'_focus-{focus_step}' if focus_step else ''}{suffix}"


def frame_entry(frame: Frame) -> dict[str, Any]:
    """What a capture's or an import's report says of one frame: its role, f-number, file in ``raw/`` and where it
    came from; a focus-stepped frame adds the direction it was driven and the focus distance its EXIF records
    (metres, None where it records none), a hint the solve's fitted step can be read against."""
    entry = {"role": frame.taken.role, "f_number": frame.f_number, "raw_file": frame.taken.raw_file,
             "source_file": frame.taken.source_file}  # fmt: skip
    if frame.taken.focus_step is not None:
        entry |= {"focus_step": frame.taken.focus_step, "exif_focus_distance_m": frame.exif.focus_distance_m}
    return entry


def _lens_value(
    recorded: float | None, given: float | None, label: str, flag: str, source: str, notes: Notes, wins: bool = False
):
    """(value, where it came from): the file's value, else the settings'; a disagreement is warned about. With
    ``wins`` the settings' value is taken over the file's."""
    if recorded is None:
        if given is None:
            raise RawFileError(f"the RAW files record no {label} and {source} gives none; pass {flag}")
        return given, source
    if wins and given is not None:
        return given, f"{source}, over the files' EXIF {recorded:.4g} m"
    if given is not None and not _close(recorded, given, FOCUS_TOLERANCE):
        notes.warnings.append(
            f"the files record {label} {recorded:.4g} m, {source} says {given:.4g} m; using the files' "
            f"(--override-exif uses {flag}'s)"
        )
    return recorded, "exif"


def assemble_scene(
    scene_id: str, name: str, settings: SceneSettings, frames: list[Frame], depth: DepthCapture | None, notes: Notes,
    agent_record: dict[str, Any] | None = None, diffraction: bool = True,
) -> Scene:  # fmt: skip
    """The scene from its decoded frames (AIF first) and the optional depth capture; ``diffraction`` whether the
    frames carry their apertures' (only a simulated body's may lack it)."""
    aif = frames[0]
    focus, focus_source = _lens_value(
        aif.exif.focus_distance_m, settings.focus_distance_m, "focus distance", "--focus-m", settings.source, notes,
        settings.over_exif,
    )  # fmt: skip
    # The lens's focal length comes from the settings where they give one: the rig file is measured, the EXIF
    # value is the zoom ring's nominal reading. Files without settings take the EXIF value.
    if settings.focal_length_m is not None:
        focal, focal_source = settings.focal_length_m, settings.source
    else:
        focal, focal_source = _lens_value(
            aif.exif.focal_length_m, None, "focal length", "--focal-length-mm", settings.source, notes
        )
    pitch, pitch_source = settings.sensor_pixel_pitch_m, settings.source
    if pitch is None:
        pitch, pitch_source = _lens_value(
            aif.exif.pixel_pitch_m, None, "pixel pitch (EXIF FocalPlaneXResolution)", "--pixel-pitch-um",
            settings.source, notes,
        )  # fmt: skip
    if not focus > focal:
        raise RawFileError(f"focus distance {focus:g} m must exceed the focal length {focal:g} m")
    infos = tuple(
        FrameInfo(f.record["file"], f.f_number, f.exposure_s, f.iso, f.taken.role, f.energy_factor,
                  f.record["energy_stop"]["f_number"] if f.record["energy_stop"]["source"] == "apex" else None,
                  f.taken.focus_step)
        for f in frames
    )  # fmt: skip
    h, w = aif.rgb.shape[:2]
    capture: dict[str, Any] = {
        "agent": f"defocus-rig capture-agent {__version__}",
        **(agent_record or {}),
        "camera": aif.exif.camera,
        "radiometry": settings.radiometry,
        "white_balance": list(aif.white_balance),
        "focus_distance_source": focus_source,
        "focal_length_source": focal_source,
        "pixel_pitch_source": pitch_source,
        "sensor_size": list(aif.linear.sensor_size),
        "working_resolution": [w, h],
        "downsample": aif.linear.downsample,
        "sensor_pixel_pitch_m": pitch,
        "frames": [f.record for f in frames],
        "warnings": notes.warnings,
    }
    realsense, depth_array = None, None
    if depth is not None:
        d = depth.stream.depth
        view = "aif" if depth.stream.registered_to_dslr else "realsense"
        if view == "aif" and depth.depth_m.shape != (h, w):
            raise InputError(
                f"depth map is {depth.depth_m.shape[1]}×{depth.depth_m.shape[0]} but the frames are {w}×{h}: depth in "
                "the DSLR's view must match the working resolution"
            )
        extrinsics = depth.stream.depth_to_color
        realsense = RealSenseInfo(
            "realsense_depth.npy", {"fx": d.fx, "fy": d.fy, "cx": d.cx, "cy": d.cy}, "m", view,
            distortion={"model": d.model, "coeffs": [float(c) for c in d.coeffs]},
            depth_to_color=None if extrinsics is None else extrinsics.to_json(),
        )  # fmt: skip
        depth_array = depth.depth_m
        capture["realsense"] = {
            **depth.metadata(),
            "valid_count_file": "raw/realsense_valid_count.npy",
            "color_file": None if depth.color is None else "raw/realsense_color.png",
        }
        if view == "realsense" and settings.calibration is None:
            notes.warnings.append(
                f"the depth is in the RealSense's own view and {settings.source} names no calibration: the server "
                "cannot score this scene until a rig-calib file is added"
            )
    info = SceneInfo(
        id=scene_id,
        name=name,
        captured_at=datetime.now(timezone.utc).isoformat(timespec="milliseconds"),
        lens=LensInfo(focal, focus, pitch * aif.linear.downsample),
        frames=infos,
        realsense=realsense,
        calibration=settings.calibration,
        extra={"capture": capture},
        diffraction=diffraction,
    )
    return Scene(info=info, frames={f.record["file"]: f.rgb for f in frames}, realsense_depth_m=depth_array)


def write_scene_folder(folder: Path, scene: Scene, depth: DepthCapture | None) -> None:
    """Write the scene's arrays and ``scene.json`` (last), and the depth capture's extras under ``raw/``."""
    write_scene(folder, scene, values=False)  # every frame was checked while it was decoded
    if depth is not None:
        write_atomic(folder / "raw/realsense_valid_count.npy", lambda h: np.save(h, depth.valid_count))
        if depth.color is not None:
            write_atomic(folder / "raw/realsense_color.png", lambda h: Image.fromarray(depth.color).save(h, "PNG"))
