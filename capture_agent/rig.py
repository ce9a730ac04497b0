"""``rig.toml``: the rig's lens, sensor, bracket, RealSense, calibration and spool settings.

Every key is shown, commented, in :data:`EXAMPLE_RIG_TOML` (``capture-agent init-rig`` writes it);
``[realsense]``, ``[calibration]`` and ``[server]`` are optional.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from capture_agent.frames import SceneSettings
from capture_agent.realsense import DEFAULT_FRAMES, FILTERS
from defocus_common import validate
from defocus_common.calibration import CalibrationError, RigCalibration, read_calibration
from defocus_common.documents import parse_toml, read_text
from defocus_common.errors import InputError
from defocus_common.scene import FOCUS_STEPS, LensInfo

EXAMPLE_RIG_TOML = """\
# rig.toml: the rig's lens, sensor, bracket, RealSense, calibration and spool (capture-agent init-rig).
[lens]
focal_length_mm = 50
focus_distance_m = 0.80        # used when the body does not report it in EXIF

[sensor]
pixel_pitch_um = 6.41          # Canon EOS 5D Mark II

[bracket]
iso = 100
f_numbers = [22, 16]           # the largest is the all-in-focus frame; see README, "The bracket"
base_f_number = 22             # the exposure below is right at this f-number
base_exposure_s = 0.25
# working_resolution = [1126, 750]   # width, height in pixels; default half the sensor
# focus_step = "near 2"        # one focus move and one more frame after the bracket: near and far apart

[realsense]
enabled = false                # true with a RealSense on USB 3
frames = 60                    # depth frames averaged
filters = []                   # "spatial", "temporal" (SDK post-processing)

# [calibration]
# file = "rig.json"            # from rig-calib; relative to this file

[spool]
dir = "spool"                  # relative to this file

[server]
target = "127.0.0.1:50051"     # the depth server, HOST:PORT
# token_file = "rig.token"     # this rig's token, when the server runs with --token-file
"""


class RigFileError(InputError):
    """rig.toml broke a rule; the message names the key."""


FOCUS_STEPS_MAX = 3


@dataclass(frozen=True)
class FocusStep:
    """One move of the focus drive after the aperture bracket, then one more frame: ``direction`` "near" or "far",
    ``steps`` the drive's step size (Canon EOS: Near/Far 1, 2, 3; Nikon: that many of its steps), ``f_number`` the
    frame's aperture (None: the bracket's widest)."""

    direction: str
    steps: int
    f_number: float | None = None

    def __str__(self) -> str:
        return f"{self.direction} {self.steps}"


def parse_focus_step(text: object, where: str) -> FocusStep | None:
    """ "near 2", "far:1" or "off" (None); InputError naming ``where`` otherwise."""
    if not isinstance(text, str):
        raise InputError(f"{where} must be 'near N', 'far N' or 'off', got {text!r}")
    words = text.replace(":", " ").split()
    if words == ["off"]:
        return None
    if len(words) != 2 or words[0] not in FOCUS_STEPS or not words[1].isdigit() or not (
            1 <= int(words[1]) <= FOCUS_STEPS_MAX):  # fmt: skip
        raise InputError(f"{where} must be 'near N', 'far N' (N 1–{FOCUS_STEPS_MAX}, the drive's step size) or "
                         f"'off', got {text!r}")  # fmt: skip
    return FocusStep(words[0], int(words[1]))


@dataclass(frozen=True)
class BracketConfig:
    iso: float
    f_numbers: tuple[float, ...]
    base_f_number: float
    base_exposure_s: float
    working_resolution: tuple[int, int] | None
    focus_step: FocusStep | None = None
    """After the bracket, one focus move and one more frame (None: off, the default)."""


@dataclass(frozen=True)
class Rig:
    """A parsed, validated rig file. Lengths in metres; ``lens`` the lens focused at its distance on the sensor's
    own pixel pitch (the scene records it at the working resolution, :meth:`LensInfo.at` gives each f-number's)."""

    path: Path
    lens: LensInfo
    bracket: BracketConfig
    realsense_enabled: bool
    realsense_frames: int
    realsense_filters: tuple[str, ...]
    calibration_file: Path | None
    spool_dir: Path
    server_target: str | None
    token_file: Path | None

    def calibration(self) -> RigCalibration | None:
        """The rig calibration, read and validated (``defocus_common.calibration``), copied into every scene;
        None when the rig names none."""
        if self.calibration_file is None:
            return None
        try:
            return read_calibration(self.calibration_file)
        except CalibrationError as error:
            raise RigFileError(f"rig.toml: calibration.file: {error}") from None


def _get(doc: dict, table: str, key: str, default: Any = ...) -> Any:
    section = doc.get(table, {})
    if not isinstance(section, dict):
        raise RigFileError(f"rig.toml: [{table}] must be a table")
    if key not in section:
        if default is ...:
            raise RigFileError(f"rig.toml: {table}.{key} is missing")
        return default
    return section[key]


def _positive(doc: dict, table: str, key: str, default: Any = ..., upper: float | None = None) -> float:
    """A number in (0, ``upper``) (> 0 without ``upper``), or the RigFileError that names it."""
    return validate.number(_get(doc, table, key, default), f"rig.toml: {table}.{key}", RigFileError, minimum=0.0,
                           maximum=upper, open_min=True, open_max=True)  # fmt: skip


def _path(base: Path, value: Any, where: str) -> Path:
    if not isinstance(value, str) or not value:
        raise RigFileError(f"rig.toml: {where} must be a path string, got {value!r}")
    path = Path(value).expanduser()
    return path if path.is_absolute() else base / path


def _focus_step(doc: dict) -> FocusStep | None:
    try:
        return parse_focus_step(_get(doc, "bracket", "focus_step", "off"), "rig.toml: bracket.focus_step")
    except InputError as error:
        raise RigFileError(str(error)) from None


def parse_rig(doc: dict[str, Any], path: Path) -> Rig:
    """Validate a decoded rig document; relative paths are taken from ``path``'s folder."""
    base = path.parent
    known = {"lens", "sensor", "bracket", "realsense", "calibration", "spool", "server"}
    unknown = sorted(set(doc) - known)
    if unknown:
        raise RigFileError(f"rig.toml: unknown table(s) {unknown}; known: {sorted(known)}")
    focal = _positive(doc, "lens", "focal_length_mm", upper=2000) / 1000.0
    focus = _positive(doc, "lens", "focus_distance_m", upper=1000)
    if focus <= focal:
        raise RigFileError(f"rig.toml: lens.focus_distance_m ({focus} m) must exceed the focal length ({focal} m)")
    pitch = _positive(doc, "sensor", "pixel_pitch_um", upper=100) * 1e-6
    f_numbers = _get(doc, "bracket", "f_numbers")
    if not isinstance(f_numbers, list) or len(f_numbers) < 2:
        raise RigFileError(f"rig.toml: bracket.f_numbers must list at least two f-numbers, got {f_numbers!r}")
    numbers = [validate.number(n, f"rig.toml: bracket.f_numbers[{i}]", RigFileError, minimum=0.5, maximum=128)
               for i, n in enumerate(f_numbers)]  # fmt: skip
    if len(set(numbers)) != len(numbers):
        raise RigFileError(f"rig.toml: bracket.f_numbers must be distinct, got {f_numbers}")
    resolution = _get(doc, "bracket", "working_resolution", None)
    if resolution is not None:
        if not isinstance(resolution, list) or len(resolution) != 2:
            raise RigFileError(f"rig.toml: bracket.working_resolution must be [width, height] in pixels, got "
                               f"{resolution!r}")  # fmt: skip
        resolution = tuple(
            validate.number(v, f"rig.toml: bracket.working_resolution[{i}]", RigFileError, minimum=2, maximum=20000,
                            integer=True, unit="px")
            for i, v in enumerate(resolution)
        )  # fmt: skip
    bracket = BracketConfig(
        iso=_positive(doc, "bracket", "iso", upper=1e6),
        f_numbers=tuple(numbers),
        base_f_number=_positive(doc, "bracket", "base_f_number", max(numbers), upper=128),
        base_exposure_s=_positive(doc, "bracket", "base_exposure_s", upper=3600),
        working_resolution=resolution,
        focus_step=_focus_step(doc),
    )
    enabled = validate.boolean(_get(doc, "realsense", "enabled", "realsense" in doc), "rig.toml: realsense.enabled",
                               RigFileError)  # fmt: skip
    frames = validate.number(_get(doc, "realsense", "frames", DEFAULT_FRAMES), "rig.toml: realsense.frames",
                             RigFileError, minimum=1, maximum=10000, integer=True)  # fmt: skip
    filters = _get(doc, "realsense", "filters", [])
    if not isinstance(filters, list) or any(f not in FILTERS for f in filters):
        raise RigFileError(f"rig.toml: realsense.filters must list some of {list(FILTERS)}, got {filters!r}")
    calibration = _get(doc, "calibration", "file", None)
    target = _get(doc, "server", "target", None)
    if target is not None and (not isinstance(target, str) or ":" not in target):
        raise RigFileError(f"rig.toml: server.target must be 'HOST:PORT', got {target!r}")
    token = _get(doc, "server", "token_file", None)
    return Rig(
        path=path,
        lens=LensInfo(focal, focus, pitch),
        bracket=bracket,
        realsense_enabled=enabled,
        realsense_frames=frames,
        realsense_filters=tuple(filters),
        calibration_file=None if calibration is None else _path(base, calibration, "calibration.file"),
        spool_dir=_path(base, _get(doc, "spool", "dir", "spool"), "spool.dir"),
        server_target=target,
        token_file=None if token is None else _path(base, token, "server.token_file"),
    )


def read_rig(path: str | Path) -> Rig:
    """Read and validate ``rig.toml``. Raises :class:`RigFileError` naming the problem."""
    path = Path(path)
    where = f"rig file {path}"
    doc = parse_toml(read_text(path, where, RigFileError), where, RigFileError)
    try:
        return parse_rig(doc, path)
    except RigFileError as error:  # parse_rig speaks of "rig.toml": name the file that was read
        raise RigFileError(str(error).replace("rig.toml:", f"{path}:", 1)) from None


def write_example_rig(path: Path) -> None:
    """Write :data:`EXAMPLE_RIG_TOML` to ``path``; an existing file is never overwritten."""
    from defocus_common.files import write_atomic

    if path.exists():
        raise FileExistsError(f"{path}: already exists; a rig file is never overwritten")
    write_atomic(path, EXAMPLE_RIG_TOML.encode())


@dataclass(frozen=True)
class CaptureSettings:
    """What a capture needs to know beyond the devices: rig.toml's (:meth:`from_rig`), or the simulator's own."""

    bracket: BracketConfig
    lens: LensInfo
    realsense_frames: int = 60
    realsense_filters: tuple[str, ...] = ()
    calibration: RigCalibration | None = None

    def scene_settings(self) -> SceneSettings:
        return SceneSettings(
            focal_length_m=self.lens.focal_length_m,
            focus_distance_m=self.lens.focus_distance_m,
            sensor_pixel_pitch_m=self.lens.pixel_pitch_m,
            working_resolution=self.bracket.working_resolution,
            calibration=self.calibration,
            source="rig.toml",
        )

    @classmethod
    def from_rig(cls, rig: Rig) -> CaptureSettings:
        return cls(
            bracket=rig.bracket,
            lens=rig.lens,
            realsense_frames=rig.realsense_frames,
            realsense_filters=rig.realsense_filters,
            calibration=rig.calibration(),
        )
