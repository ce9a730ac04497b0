"""The scene directory: ``scene.json`` plus ``.npy`` arrays. One reader and one writer, used by both sides.

Layout (schema 2; schema-1 scenes still read)::

    scene.json            metadata, below
    <frame>.npy           float32 [H, W, 3] linear RGB, energy-normalised to the AIF frame
    <realsense>.npy       float32 [h, w] RealSense depth in metres, 0 = invalid (optional)

``scene.json`` keys (other tools rely on these names; new fields may be added, none renamed):

- ``schema`` (int, 2), ``id`` (a :class:`~defocus_common.ids.SceneId`), ``name`` (str), ``captured_at`` (ISO 8601)
- ``lens``: ``focal_length_m``, ``focus_distance_m``, ``pixel_pitch_m`` (pitch at the stored resolution)
- ``frames``: list of ``{file, f_number, exposure_s, iso, role, energy_factor, aperture_f_number, focus_step}``;
  ``role`` is ``aif`` (exactly one, ``energy_factor`` 1), ``blurred``, or ``focus_step`` (at most one: a frame taken
  after the focus was driven, ``focus_step`` ``"near"`` or ``"far"`` the direction; where to is fitted from the
  images); ``energy_factor`` is the factor already applied
  to bring the frame to the AIF exposure, (t_aif / t) · (N² / N_aif²); ``f_number`` is the marked stop,
  ``aperture_f_number`` (optional) the real one the file records (APEX), which the lens model uses
- ``realsense`` (optional): ``{file, intrinsics: {fx, fy, cx, cy}, depth_units: "m", view, distortion,
  depth_to_color}``; ``view`` is ``"aif"`` when the depth is already registered to the AIF frame (same
  H×W), ``"realsense"`` when it is in the RealSense's own camera and needs the rig calibration.
  ``distortion``: ``{model, coeffs}`` of the depth camera as the SDK reports it (model one of
  :data:`DISTORTION_MODELS`, five coefficients); ``depth_to_color``: ``{rotation (3×3, row-major),
  translation_m}`` with X_color = R · X_depth + t, or null when the depth is in the colour camera's
  frame. In view ``"realsense"`` both are required: a scene never falls back silently to no distortion
  and an identity pose. Schema 1 kept them in ``capture.realsense`` (``depth_intrinsics``,
  ``depth_to_color``), where the reader still finds them.
- ``calibration`` (optional): the rig calibration object (:mod:`defocus_common.calibration`), or null
- ``diffraction`` (optional, default true): whether the frames carry their apertures' diffraction. Real frames always
  do; the ideal simulated body renders none and says so (the solve's ``diffraction auto`` reads this)
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from defocus_common import validate
from defocus_common.calibration import CalibrationError, RigCalibration, parse_calibration
from defocus_common.camera import PinholeCamera, RigidTransform, rotation_problem
from defocus_common.documents import read_json
from defocus_common.errors import InputError
from defocus_common.files import refuse_overwrite, write_atomic
from defocus_common.ids import IdError, SceneId
from defocus_common.lens import ThinLens

SCHEMA_VERSION = 2
READABLE_SCHEMAS = (1, 2)
DISTORTION_MODELS = (
    "none",
    "brown_conrady",
    "inverse_brown_conrady",
    "modified_brown_conrady",
    "kannala_brandt4",
    "ftheta",
)  # the SDK's rs2_distortion
NO_DISTORTION = {"model": "none", "coeffs": [0.0] * 5}
ROLES = ("aif", "blurred", "focus_step")
FOCUS_STEPS = ("near", "far")
REALSENSE_VIEWS = ("aif", "realsense")
_SAFE_FILE = re.compile(r"[A-Za-z0-9._-]{1,128}\.npy")


class SceneError(InputError):
    """A scene directory or its ``scene.json`` broke the format; the message names the field."""


@dataclass(frozen=True)
class LensInfo:
    focal_length_m: float
    focus_distance_m: float
    pixel_pitch_m: float

    def at(self, f_number: float) -> ThinLens:
        """The thin lens of this scene stopped to ``f_number``."""
        return ThinLens(self.focal_length_m, self.focus_distance_m, f_number, self.pixel_pitch_m)


@dataclass(frozen=True)
class FrameInfo:
    """One frame of ``scene.json`` (the module docstring). ``f_number`` is the marked one (what EXIF's FNumber
    says, and what ``--blurred`` names); ``aperture_f_number`` the aperture's real one where the file records it
    (APEX ApertureValue: "f/22" is f/22.63), which the lens model uses."""

    file: str
    f_number: float
    exposure_s: float
    iso: float
    role: str
    energy_factor: float
    aperture_f_number: float | None = None
    focus_step: str | None = None
    """Role ``focus_step``: the direction the focus was driven before it ("near" or "far"); None otherwise."""

    @property
    def optics_f_number(self) -> float:
        """The f-number the lens model uses: the real one where known, else the marked one."""
        return self.f_number if self.aperture_f_number is None else self.aperture_f_number


@dataclass(frozen=True)
class RealSenseInfo:
    """The scene's RealSense section (see the module docstring): ``distortion`` ``{model, coeffs}``,
    ``depth_to_color`` ``{rotation, translation_m}`` or None."""

    file: str
    intrinsics: dict[str, float]
    depth_units: str = "m"
    view: str = "aif"
    distortion: dict[str, Any] = field(default_factory=lambda: dict(NO_DISTORTION))
    depth_to_color: dict[str, Any] | None = None

    def camera(self, size: tuple[int, int]) -> PinholeCamera:
        """The depth camera of a depth map of ``size`` (w, h). OpenCV's model is Brown–Conrady: the coefficients
        of the SDK's other models are not applied (the D4xx depth streams report zeros)."""
        i = self.intrinsics
        brown = self.distortion["model"] == "brown_conrady"
        return PinholeCamera.from_intrinsics(
            i["fx"], i["fy"], i["cx"], i["cy"], size, self.distortion["coeffs"] if brown else None
        )

    def color_from_depth(self) -> RigidTransform:
        """X_color = R · X_depth + t (identity where the depth is in the colour camera's frame)."""
        if self.depth_to_color is None:
            return RigidTransform.identity()
        pose = self.depth_to_color
        return RigidTransform(np.asarray(pose["rotation"], np.float64), np.asarray(pose["translation_m"], np.float64))


@dataclass(frozen=True)
class SceneInfo:
    """Everything ``scene.json`` says. ``extra`` keeps fields this reader does not know, for round trips."""

    id: str
    name: str
    captured_at: str
    lens: LensInfo
    frames: tuple[FrameInfo, ...]
    realsense: RealSenseInfo | None = None
    calibration: RigCalibration | None = None
    schema: int = SCHEMA_VERSION
    extra: dict[str, Any] = field(default_factory=dict)
    diffraction: bool = True
    """Whether the frames carry their apertures' diffraction (real frames always do)."""

    @property
    def aif(self) -> FrameInfo:
        return next(f for f in self.frames if f.role == "aif")

    @property
    def blurred(self) -> tuple[FrameInfo, ...]:
        return tuple(f for f in self.frames if f.role == "blurred")

    @property
    def focus_stepped(self) -> FrameInfo | None:
        """The frame taken after a focus step, if the scene has one."""
        return next((f for f in self.frames if f.role == "focus_step"), None)

    def to_json(self) -> dict[str, Any]:
        doc: dict[str, Any] = dict(self.extra)
        doc.update(
            schema=self.schema,
            id=self.id,
            name=self.name,
            captured_at=self.captured_at,
            lens=vars(self.lens).copy(),
            frames=[{k: v for k, v in vars(f).items() if v is not None} for f in self.frames],
            realsense=None if self.realsense is None else json.loads(json.dumps(vars(self.realsense))),
            calibration=None if self.calibration is None else self.calibration.doc,
            diffraction=self.diffraction,
        )
        return doc


@dataclass(frozen=True)
class Scene:
    """A validated scene with its arrays loaded. ``frames`` maps each frame's file name to its array."""

    info: SceneInfo
    frames: dict[str, np.ndarray]
    realsense_depth_m: np.ndarray | None
    root: Path | None = None

    @property
    def aif_image(self) -> np.ndarray:
        return self.frames[self.info.aif.file]

    def image(self, frame: FrameInfo) -> np.ndarray:
        return self.frames[frame.file]


# --- field checks -------------------------------------------------------------------------------


# The shared checks (defocus_common.validate), speaking of scene.json and raising SceneError.


def _require(doc: dict[str, Any], key: str, where: str) -> Any:
    return validate.required(doc, key, f"scene.json: {where}", SceneError)


def _number(value: Any, where: str, *, positive: bool = True) -> float:
    bound = {"minimum": 0.0, "open_min": True} if positive else {}
    return validate.number(value, f"scene.json: {where}", SceneError, **bound)


def _aperture(item: dict[str, Any], where: str) -> float | None:
    """A frame's ``aperture_f_number``: absent, or a positive number within a third of a stop of its f_number."""
    if item.get("aperture_f_number") is None:
        return None
    real = _number(item["aperture_f_number"], where + "aperture_f_number")
    marked = _number(_require(item, "f_number", where), where + "f_number")
    if abs(math.log2(real / marked)) > 1.0 / 6.0:
        raise SceneError(f"scene.json: {where}aperture_f_number must be within a third of a stop of f_number "
                         f"(f/{marked:g}), got {real:g}")  # fmt: skip
    return real


def _focus_step(item: dict[str, Any], role: str, where: str) -> str | None:
    value = item.get("focus_step")
    if role != "focus_step":
        if value is not None:
            raise SceneError(f"scene.json: {where}focus_step belongs to a frame with role 'focus_step', not {role!r}")
        return None
    if value not in FOCUS_STEPS:
        raise SceneError(f"scene.json: {where}focus_step must be one of {FOCUS_STEPS} (the direction the focus was "
                         f"driven), got {value!r}")  # fmt: skip
    return value


def _string(value: Any, where: str) -> str:
    return validate.string(value, f"scene.json: {where}", SceneError)


def _file_name(value: Any, where: str) -> str:
    name = _string(value, where)
    if not _SAFE_FILE.fullmatch(name) or name.startswith("."):
        raise SceneError(f"scene.json: {where} must be a plain file name ending in .npy ([A-Za-z0-9._-]), got {name!r}")
    return name


def _object(value: Any, where: str) -> dict[str, Any]:
    return validate.mapping(value, f"scene.json: {where}", SceneError)


def _distortion(value: Any, where: str) -> dict[str, Any]:
    value = _object(value, where)
    model = _string(_require(value, "model", where + "."), where + ".model")
    if model not in DISTORTION_MODELS:
        raise SceneError(f"scene.json: {where}.model must be one of {DISTORTION_MODELS}, got {model!r}")
    coeffs = _require(value, "coeffs", where + ".")
    if not isinstance(coeffs, list) or len(coeffs) != 5:
        raise SceneError(f"scene.json: {where}.coeffs must list 5 numbers, got {coeffs!r}")
    return {
        "model": model,
        "coeffs": [_number(c, f"{where}.coeffs[{i}]", positive=False) for i, c in enumerate(coeffs)],
    }


def _extrinsics(value: Any, where: str) -> dict[str, Any] | None:
    if value is None:
        return None
    value = _object(value, where)
    rows = _require(value, "rotation", where + ".")
    if not isinstance(rows, list) or len(rows) != 3 or not all(isinstance(r, list) and len(r) == 3 for r in rows):
        raise SceneError(f"scene.json: {where}.rotation must be 3×3 (a list of three rows of three), got {rows!r}")
    rotation = [[_number(v, f"{where}.rotation[{i}][{j}]", positive=False) for j, v in enumerate(r)]
                for i, r in enumerate(rows)]  # fmt: skip
    problem = rotation_problem(rotation)
    if problem is not None:
        raise SceneError(f"scene.json: {where}.rotation must be a rotation (orthonormal, determinant 1): {problem}")
    t = _require(value, "translation_m", where + ".")
    if not isinstance(t, list) or len(t) != 3:
        raise SceneError(f"scene.json: {where}.translation_m must list 3 numbers, got {t!r}")
    translation = [_number(v, f"{where}.translation_m[{i}]", positive=False) for i, v in enumerate(t)]
    if np.linalg.norm(translation) > 1.0:
        raise SceneError(f"scene.json: {where}.translation_m must be in metres (under 1 m between two lenses of one "
                         f"device), got {translation}")  # fmt: skip
    return {"rotation": rotation, "translation_m": translation}


def parse_scene_info(doc: Any) -> SceneInfo:
    """Validate a decoded ``scene.json`` document (without touching arrays) and return its SceneInfo."""
    doc = _object(doc, "the top level")
    schema = _require(doc, "schema", "")
    if schema not in READABLE_SCHEMAS or isinstance(schema, bool):
        raise SceneError(f"scene.json: unknown schema version {schema!r} (this reader knows {READABLE_SCHEMAS})")
    try:
        scene_id = SceneId(_require(doc, "id", ""), "id")
    except IdError as error:
        raise SceneError(f"scene.json: {error}") from None
    name = _string(_require(doc, "name", ""), "name")
    captured_at = _string(_require(doc, "captured_at", ""), "captured_at")
    try:
        datetime.fromisoformat(captured_at)
    except ValueError:
        raise SceneError(f"scene.json: captured_at must be an ISO 8601 time, got {captured_at!r}") from None

    lens_doc = _object(_require(doc, "lens", ""), "lens")
    lens = LensInfo(
        **{f.name: _number(_require(lens_doc, f.name, "lens."), f"lens.{f.name}") for f in dataclasses.fields(LensInfo)}
    )
    if lens.focus_distance_m <= lens.focal_length_m:
        raise SceneError(
            f"scene.json: lens.focus_distance_m must be > lens.focal_length_m ({lens.focal_length_m} m), "
            f"got {lens.focus_distance_m} m"
        )

    frames_doc = _require(doc, "frames", "")
    if not isinstance(frames_doc, list) or not frames_doc:
        raise SceneError("scene.json: frames must be a non-empty list")
    frames = []
    for i, item in enumerate(frames_doc):
        where = f"frames[{i}]."
        item = _object(item, f"frames[{i}]")
        role = _string(_require(item, "role", where), where + "role")
        if role not in ROLES:
            raise SceneError(f"scene.json: {where}role must be one of {ROLES}, got {role!r}")
        frames.append(
            FrameInfo(
                file=_file_name(_require(item, "file", where), where + "file"),
                f_number=_number(_require(item, "f_number", where), where + "f_number"),
                exposure_s=_number(_require(item, "exposure_s", where), where + "exposure_s"),
                iso=_number(_require(item, "iso", where), where + "iso"),
                role=role,
                energy_factor=_number(_require(item, "energy_factor", where), where + "energy_factor"),
                aperture_f_number=_aperture(item, where),
                focus_step=_focus_step(item, role, where),
            )
        )
    aifs = [i for i, f in enumerate(frames) if f.role == "aif"]
    if len(aifs) != 1:
        raise SceneError(f"scene.json: frames must hold exactly one frame with role 'aif', found {len(aifs)}")
    aif = frames[aifs[0]]
    if aif.energy_factor != 1.0:
        raise SceneError(
            f"scene.json: frames[{aifs[0]}].energy_factor of the aif frame must be 1, got {aif.energy_factor}"
        )
    for i, frame in enumerate(frames):
        if frame.role != "aif" and frame.f_number == aif.f_number:
            raise SceneError(
                f"scene.json: frames[{i}].f_number equals the aif frame's (f/{aif.f_number:g}): "
                f"a {frame.role} frame must be taken at another aperture"
            )
    stepped = [i for i, f in enumerate(frames) if f.role == "focus_step"]
    if len(stepped) > 1:
        raise SceneError(f"scene.json: frames may hold one frame with role 'focus_step', found {len(stepped)}")
    names = [f.file for f in frames]
    if len(set(names)) != len(names):
        raise SceneError(f"scene.json: frames[].file must be distinct, got {names}")

    realsense = None
    rs_doc = doc.get("realsense")
    if rs_doc is not None:
        rs_doc = _object(rs_doc, "realsense")
        intr_doc = _object(_require(rs_doc, "intrinsics", "realsense."), "realsense.intrinsics")
        intrinsics = {
            k: _number(
                _require(intr_doc, k, "realsense.intrinsics."), f"realsense.intrinsics.{k}", positive=k in ("fx", "fy")
            )
            for k in ("fx", "fy", "cx", "cy")
        }
        units = _string(rs_doc.get("depth_units", "m"), "realsense.depth_units")
        if units != "m":
            raise SceneError(f"scene.json: realsense.depth_units must be 'm' (arrays hold metres), got {units!r}")
        view = _string(rs_doc.get("view", "aif"), "realsense.view")
        if view not in REALSENSE_VIEWS:
            raise SceneError(f"scene.json: realsense.view must be one of {REALSENSE_VIEWS}, got {view!r}")
        if schema == 1:  # the agent kept the SDK's record beside the section, unvalidated
            sdk = doc.get("capture", {}).get("realsense") if isinstance(doc.get("capture"), dict) else None
            sdk = sdk if isinstance(sdk, dict) else {}
            depth_intr = sdk.get("depth_intrinsics") if isinstance(sdk.get("depth_intrinsics"), dict) else {}
            legacy = {"model": depth_intr.get("model", "none"), "coeffs": depth_intr.get("coeffs", [0.0] * 5)}
            distortion = _distortion(legacy, "capture.realsense.depth_intrinsics")
            extrinsics = _extrinsics(sdk.get("depth_to_color"), "capture.realsense.depth_to_color")
        else:
            if view == "realsense":  # never scored silently without them
                for key, note in (("distortion", ""), ("depth_to_color", "; null when the depth is in the colour "
                                                      "camera's frame")):  # fmt: skip
                    if key not in rs_doc:
                        raise SceneError(
                            f"scene.json: realsense.{key} is missing (required when view is 'realsense'{note})"
                        )
            distortion = _distortion(rs_doc.get("distortion", NO_DISTORTION), "realsense.distortion")
            extrinsics = _extrinsics(rs_doc.get("depth_to_color"), "realsense.depth_to_color")
        realsense = RealSenseInfo(
            file=_file_name(_require(rs_doc, "file", "realsense."), "realsense.file"),
            intrinsics=intrinsics,
            depth_units=units,
            view=view,
            distortion=distortion,
            depth_to_color=extrinsics,
        )
        if realsense.file in names:
            raise SceneError(f"scene.json: realsense.file {realsense.file!r} is also a frame's file")
    calibration = doc.get("calibration")
    if calibration is not None:
        try:
            calibration = parse_calibration(_object(calibration, "calibration"))
        except CalibrationError as error:
            raise SceneError(f"scene.json: {error}") from None
    diffraction = doc.get("diffraction", True)
    if not isinstance(diffraction, bool):
        raise SceneError(f"scene.json: diffraction must be true or false, got {diffraction!r}")
    known = {"schema", "id", "name", "captured_at", "lens", "frames", "realsense", "calibration", "diffraction"}
    return SceneInfo(
        id=scene_id,
        name=name,
        captured_at=captured_at,
        lens=lens,
        frames=tuple(frames),
        realsense=realsense,
        calibration=calibration,
        extra={k: v for k, v in doc.items() if k not in known},
        diffraction=diffraction,
    )


def _check_frame_array(array: np.ndarray, where: str, shape: tuple[int, ...] | None, values: bool = True) -> None:
    if array.dtype != np.float32:
        raise SceneError(f"{where} must be float32, got {array.dtype}")
    if array.ndim != 3 or array.shape[2] != 3 or array.shape[0] < 1 or array.shape[1] < 1:
        raise SceneError(f"{where} must have shape [H, W, 3], got {list(array.shape)}")
    if shape is not None and array.shape != shape:
        raise SceneError(
            f"{where} has shape {list(array.shape)}, but the aif frame has {list(shape)}: frames must match"
        )
    if values:
        check_frame_values(array, where)


def check_frame_values(values: np.ndarray, where: str) -> None:
    """Frame values must be finite (any block of a frame may be checked on its own)."""
    if not np.isfinite(values).all():
        raise SceneError(f"{where} holds non-finite values (NaN or inf)")


def check_depth_values(values: np.ndarray, where: str) -> None:
    """Depth values must be finite and ≥ 0 (any block of a depth map may be checked on its own)."""
    if not np.isfinite(values).all() or (values < 0).any():
        raise SceneError(f"{where} must hold finite depths ≥ 0 m (0 = invalid)")


def _check_depth_array(array: np.ndarray, where: str, shape: tuple[int, int] | None, values: bool = True) -> None:
    if array.dtype != np.float32:
        raise SceneError(f"{where} must be float32, got {array.dtype}")
    if array.ndim != 2:
        raise SceneError(f"{where} must have shape [H, W], got {list(array.shape)}")
    if shape is not None and array.shape != shape:
        raise SceneError(
            f"{where} has shape {list(array.shape)}; with view 'aif' it must match the aif frame {list(shape)}"
        )
    if values:
        check_depth_values(array, where)


def validate_arrays(
    info: SceneInfo, frames: dict[str, np.ndarray], realsense_depth_m: np.ndarray | None, *, values: bool = True
) -> None:
    """Check every array against ``info``: dtype, shape, agreement between frames, and (``values``) finiteness."""
    aif = frames.get(info.aif.file)
    if aif is None:
        raise SceneError(f"aif frame {info.aif.file!r} has no array")
    _check_frame_array(aif, f"frame {info.aif.file}", None, values)
    for frame in info.frames:
        if frame.file not in frames:
            raise SceneError(f"frame {frame.file!r} has no array")
        _check_frame_array(frames[frame.file], f"frame {frame.file}", aif.shape, values)
    extra = sorted(set(frames) - {f.file for f in info.frames})
    if extra:
        raise SceneError(f"arrays {extra} are not frames of scene.json")
    if (info.realsense is None) != (realsense_depth_m is None):
        raise SceneError("realsense depth array and scene.json's realsense entry must come together")
    if info.realsense is not None and realsense_depth_m is not None:
        shape = aif.shape[:2] if info.realsense.view == "aif" else None
        _check_depth_array(realsense_depth_m, f"realsense depth {info.realsense.file}", shape, values)


def _load_npy(path: Path, where: str, mmap: bool) -> np.ndarray:
    if not path.is_file():
        raise SceneError(f"{where}: file {path.name!r} is missing from {path.parent}")
    try:
        return np.load(path, allow_pickle=False, mmap_mode="r" if mmap else None)
    except (ValueError, OSError, EOFError) as error:
        raise SceneError(f"{where}: {path.name!r} is not a readable .npy array ({error})") from None


def reference_name(info: SceneInfo) -> str:
    """What took a scene's reference depth, as its capture recorded it: the RealSense's model and serial, the
    simulated RealSense, or ``depth map NAME`` for a file given to ``import --depth``."""
    capture = info.extra.get("capture")
    realsense = capture.get("realsense") if isinstance(capture, dict) else None
    recorded = realsense.get("device") if isinstance(realsense, dict) else None
    return recorded.strip()[:80] if isinstance(recorded, str) and recorded.strip() else "RealSense"


def scene_folder(path: Path) -> Path:
    """A scene folder as the user named it, or a one-line error saying what they named instead."""
    if path.is_file():
        if path.name == "scene.json":
            raise InputError(f"{path}: pass the scene's folder, {path.parent}, not its scene.json")
        raise InputError(f"{path}: is a file; pass the scene folder (the one holding scene.json)")
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such folder")
    if not (path / "scene.json").is_file():
        raise InputError(f"{path}: holds no scene.json; not a scene folder")
    return path


def read_scene(directory: str | os.PathLike[str], *, mmap: bool = False, values: bool = True) -> Scene:
    """Read and validate a scene directory. Raises :class:`SceneError` naming the first problem found.

    ``mmap`` maps the arrays read-only instead of reading them; ``values=False`` skips the checks
    that read every value (for a caller that checked them while writing the files).
    """
    root = Path(directory)
    meta = root / "scene.json"
    if not meta.is_file():
        raise SceneError(f"{root} is not a scene directory: scene.json is missing")
    info = parse_scene_info(read_json(meta, "scene.json", SceneError))
    frames = {f.file: _load_npy(root / f.file, f"frame {f.file}", mmap) for f in info.frames}
    depth = None
    if info.realsense is not None:
        depth = _load_npy(root / info.realsense.file, f"realsense depth {info.realsense.file}", mmap)
    validate_arrays(info, frames, depth, values=values)
    return Scene(info=info, frames=frames, realsense_depth_m=depth, root=root)


def write_scene(directory: str | os.PathLike[str], scene: Scene, *, values: bool = True) -> Path:
    """Write ``scene`` as a scene directory; arrays first, ``scene.json`` last, each atomically.

    ``values=False`` skips the finiteness scan for a caller that checked every value already.

    Refuses (FileExistsError) to write into a directory that already holds a ``scene.json`` or any of
    the scene's array files: nothing captured is ever overwritten. Returns the directory.
    """
    root = Path(directory)
    info = parse_scene_info(scene.info.to_json())  # the same checks the reader makes
    validate_arrays(info, scene.frames, scene.realsense_depth_m, values=values)
    arrays = dict(scene.frames)
    if info.realsense is not None and scene.realsense_depth_m is not None:
        arrays[info.realsense.file] = scene.realsense_depth_m
    root.mkdir(parents=True, exist_ok=True)
    refuse_overwrite(root, ["scene.json", *arrays], "a scene is never overwritten")
    for name, array in arrays.items():
        write_atomic(root / name, lambda handle, a=array: np.save(handle, np.ascontiguousarray(a), allow_pickle=False))
    text = json.dumps(info.to_json(), indent=2, sort_keys=False) + "\n"
    write_atomic(root / "scene.json", text.encode("utf-8"))
    return root
