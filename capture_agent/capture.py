"""One scene from the rig: bracket the DSLR, average the RealSense, decode, normalise, write to the spool.

The camera thread captures while this thread decodes the previous frame (a queue of one frame:
bounded memory). Every RAW file is on disk, fsync'd, before it is decoded, so a kill at any point
loses nothing captured; the scene appears in the spool's pending/ by one rename once complete.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from capture_agent import __version__
from capture_agent.bracket import PlannedFrame, plan_bracket, run_bracket
from capture_agent.camera.base import Camera, Exposure, Shot
from capture_agent.exif import ShotExif, read_exif
from capture_agent.raw import LinearFrame, as_shot_white_balance, decode_raw
from capture_agent.realsense import DepthCamera, DepthCapture, capture_depth
from capture_agent.rig import BracketConfig, Rig
from capture_agent.spool import Spool
from defocus_common.energy import energy_factor, energy_normalise
from defocus_common.files import write_atomic
from defocus_common.scene import (
    FrameInfo,
    LensInfo,
    RealSenseInfo,
    Scene,
    SceneInfo,
    check_frame_values,
    write_scene,
)

SATURATED_LIMIT = 0.005
"""A frame with more than this fraction of saturated pixels is flagged."""
UNDEREXPOSED_LEVEL = 0.02
"""A frame whose 99th-percentile level (before normalisation, 1 = white) is below this is flagged."""
RAW_ESTIMATE_BYTES = 64 * 2**20
"""Space reserved per RAW file before the first one shows its real size."""


@dataclass(frozen=True)
class CaptureSettings:
    """What a capture needs to know beyond the devices (from rig.toml, or the simulator's own)."""

    bracket: BracketConfig
    focal_length_m: float
    focus_distance_m: float
    sensor_pixel_pitch_m: float
    realsense_frames: int = 60
    realsense_filters: tuple[str, ...] = ()
    calibration: dict[str, Any] | None = None

    @classmethod
    def from_rig(cls, rig: Rig) -> CaptureSettings:
        return cls(
            bracket=rig.bracket,
            focal_length_m=rig.focal_length_m,
            focus_distance_m=rig.focus_distance_m,
            sensor_pixel_pitch_m=rig.sensor_pixel_pitch_m,
            realsense_frames=rig.realsense_frames,
            realsense_filters=rig.realsense_filters,
            calibration=rig.calibration(),
        )


@dataclass
class CaptureReport:
    """What happened: the scene folder, warnings for a person to read, and timings in seconds."""

    scene_dir: Path
    scene_id: str
    warnings: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class _Taken:
    planned: PlannedFrame
    reported: Exposure
    shot: Shot
    raw_file: str


Progress = Callable[[str, int, int], None]
"""progress(stage, done, total): stage is 'capture', 'decode' or 'realsense'."""


def _exposure_json(e: Exposure) -> dict[str, Any]:
    return {"f_number": e.f_number, "exposure_s": e.exposure_s, "iso": e.iso}


def _frame_file(role: str, f_number: float) -> str:
    return f"{role}_f{f_number:g}.npy"


def capture_scene(
    camera: Camera,
    depth_camera: DepthCamera | None,
    settings: CaptureSettings,
    spool: Spool,
    name: str,
    *,
    progress: Progress | None = None,
) -> CaptureReport:
    """Capture one scene into ``spool`` (pending/) and return its report. Raises on any device error;
    whatever was captured before the error stays in the spool's .partial/ folder."""
    plan = plan_bracket(settings.bracket, camera.choices())
    spool.check_space(len(plan) * RAW_ESTIMATE_BYTES)
    scene_id = spool.new_id(name)
    report = capture_into(
        spool.begin(scene_id), camera, depth_camera, settings, name, scene_id,
        plan=plan, check_space=spool.check_space, progress=progress,
    )  # fmt: skip
    report.scene_dir = spool.commit(report.scene_dir)
    return report


def capture_into(
    folder: Path,
    camera: Camera,
    depth_camera: DepthCamera | None,
    settings: CaptureSettings,
    name: str,
    scene_id: str,
    *,
    plan: list[PlannedFrame] | None = None,
    check_space: Callable[[int], None] | None = None,
    progress: Progress | None = None,
) -> CaptureReport:
    """Capture one scene into ``folder`` (new or empty; RAW files go to ``folder/raw/`` as they arrive)."""
    notify = progress or (lambda stage, done, total: None)
    t0 = time.monotonic()
    plan = plan if plan is not None else plan_bracket(settings.bracket, camera.choices())
    folder.mkdir(parents=True, exist_ok=True)
    if any(p.name != "raw" or any(p.iterdir()) for p in folder.iterdir()):
        raise FileExistsError(f"{folder} is not empty; a capture never overwrites anything")
    (folder / "raw").mkdir(exist_ok=True)
    report = CaptureReport(scene_dir=folder, scene_id=scene_id)
    for frame in plan:
        if abs(frame.snap_error_stops) > 1 / 6 + 1e-9:
            report.warnings.append(
                f"f/{frame.f_number:g}: the body has no {frame.ideal_exposure_s:.4g} s; using {frame.exposure_s:.4g} s "
                f"({frame.snap_error_stops:+.2f} stops; energy normalisation uses the EXIF value)"
            )

    depth_result: dict[str, Any] = {}
    depth_thread = None
    if depth_camera is not None:

        def depth_job() -> None:
            try:
                notify("realsense", 0, settings.realsense_frames)
                depth_result["capture"] = capture_depth(
                    depth_camera, settings.realsense_frames, filters=settings.realsense_filters
                )
                notify("realsense", settings.realsense_frames, settings.realsense_frames)
            except BaseException as error:  # re-raised in the capturing thread
                depth_result["error"] = error

        depth_thread = threading.Thread(target=depth_job, name="realsense", daemon=True)
        depth_thread.start()

    shots: queue.Queue[_Taken | BaseException | None] = queue.Queue(maxsize=1)
    stop = threading.Event()  # set when decoding failed: the camera stops after the frame it is taking

    def hand_over(item: _Taken | BaseException | None) -> None:
        while not stop.is_set():
            try:
                shots.put(item, timeout=0.1)
                return
            except queue.Full:
                continue

    def camera_job() -> None:
        try:
            for i, (planned, reported, shot) in enumerate(run_bracket(camera, plan)):
                suffix = Path(shot.filename).suffix.lower() or ".raw"
                raw_file = f"raw/{i + 1:02d}_f{planned.f_number:g}{suffix}"
                write_atomic(folder / raw_file, shot.data)
                notify("capture", i + 1, len(plan))
                hand_over(_Taken(planned, reported, shot, raw_file))
                if stop.is_set():
                    return
                if check_space is not None and i + 1 < len(plan):
                    check_space((len(plan) - i - 1) * len(shot.data))
            hand_over(None)
        except BaseException as error:
            hand_over(error)

    camera_thread = threading.Thread(target=camera_job, name="camera", daemon=True)
    camera_thread.start()

    frames: list[_Frame] = []
    white_balance = None
    try:
        while (item := shots.get()) is not None:
            if isinstance(item, BaseException):
                raise item
            if white_balance is None:  # the all-in-focus frame comes first; its as-shot balance is the scene's
                white_balance = as_shot_white_balance(item.shot.data)
            frames.append(_process(item, frames[0].exif if frames else None, white_balance, settings, report))
            notify("decode", len(frames), len(plan))
    finally:
        stop.set()
        camera_thread.join()
    report.timings["bracket_s"] = time.monotonic() - t0

    depth: DepthCapture | None = None
    if depth_thread is not None:
        depth_thread.join()
        if "error" in depth_result:
            raise depth_result["error"]
        depth = depth_result["capture"]

    scene = _assemble(scene_id, name, settings, frames, white_balance, depth, report)
    write_scene(folder, scene, values=False)  # every frame was checked while it was decoded
    if depth is not None:
        write_atomic(folder / "raw/realsense_valid_count.npy", lambda h: np.save(h, depth.valid_count))
        if depth.color is not None:
            write_atomic(folder / "raw/realsense_color.png", lambda h: Image.fromarray(depth.color).save(h, "PNG"))
    report.timings["total_s"] = time.monotonic() - t0
    return report


@dataclass(frozen=True)
class _Frame:
    """One decoded, energy-normalised frame and what the scene records about it."""

    taken: _Taken
    exif: ShotExif
    linear: LinearFrame
    rgb: np.ndarray
    energy_factor: float
    record: dict[str, Any]


def _process(
    item: _Taken, aif: ShotExif | None, white_balance: tuple[float, float, float], settings: CaptureSettings,
    report: CaptureReport,
) -> _Frame:  # fmt: skip
    """Decode one RAW file, normalise it to the all-in-focus exposure (``aif``; None for the AIF itself)."""
    exif = read_exif(item.shot.data)
    linear = decode_raw(item.shot.data, white_balance, settings.bracket.working_resolution)
    check_frame_values(linear.rgb, f"frame {item.raw_file}")
    if aif is None:
        rgb, factor = linear.rgb, 1.0
    else:
        rgb = energy_normalise(linear.rgb, exif.exposure_s, exif.f_number, aif.exposure_s, aif.f_number)
        factor = energy_factor(exif.exposure_s, exif.f_number, aif.exposure_s, aif.f_number)
    saturated = float(linear.saturated.mean())
    level = float(np.percentile(linear.rgb[::2, ::2], 99))
    flags = []
    if saturated > SATURATED_LIMIT:
        flags.append("saturated")
        report.warnings.append(
            f"f/{exif.f_number:g}: {100 * saturated:.1f} % of pixels saturated; shorten bracket.base_exposure_s"
        )
    if level < UNDEREXPOSED_LEVEL:
        flags.append("underexposed")
        report.warnings.append(
            f"f/{exif.f_number:g}: badly underexposed (99th percentile {level:.3f} of white); "
            "lengthen bracket.base_exposure_s"
        )
    said = item.reported
    if abs(exif.f_number - said.f_number) > 1e-3 * exif.f_number or abs(exif.exposure_s - said.exposure_s) > (
        1e-3 * exif.exposure_s
    ):
        report.warnings.append(
            f"frame {item.raw_file}: EXIF says f/{exif.f_number:g}, {exif.exposure_s:.4g} s but the camera "
            f"reported f/{said.f_number:g}, {said.exposure_s:.4g} s; the EXIF values are used"
        )
    record = {
        "file": _frame_file(item.planned.role, exif.f_number),
        "raw_file": item.raw_file,
        "camera_file": item.shot.filename,
        "planned": asdict(item.planned),
        "reported_by_camera": _exposure_json(said),
        "exif": asdict(exif),
        "saturated_fraction": saturated,
        "level_p99": level,
        "flags": flags,
    }
    return _Frame(item, exif, linear, rgb, factor, record)


def _assemble(
    scene_id: str,
    name: str,
    settings: CaptureSettings,
    frames: list[_Frame],
    white_balance: tuple[float, float, float] | None,
    depth: DepthCapture | None,
    report: CaptureReport,
) -> Scene:
    aif = frames[0]
    focus = aif.exif.focus_distance_m
    focus_source = "exif"
    if focus is None:
        focus, focus_source = settings.focus_distance_m, "rig"
    elif abs(focus - settings.focus_distance_m) > 0.05 * settings.focus_distance_m:
        report.warnings.append(
            f"the lens reports focus at {focus:.3f} m, rig.toml says {settings.focus_distance_m:.3f} m; "
            "using the lens's"
        )
    infos = [
        FrameInfo(
            f.record["file"], f.exif.f_number, f.exif.exposure_s, f.exif.iso, f.taken.planned.role, f.energy_factor
        )
        for f in frames
    ]
    h, w = aif.rgb.shape[:2]
    realsense, depth_array = None, None
    capture: dict[str, Any] = {
        "agent": f"defocus-rig capture-agent {__version__}",
        "camera": aif.exif.camera,
        "white_balance": list(white_balance or (1.0, 1.0, 1.0)),
        "focus_distance_source": focus_source,
        "sensor_size": list(aif.linear.sensor_size),
        "working_resolution": [w, h],
        "downsample": aif.linear.downsample,
        "sensor_pixel_pitch_m": settings.sensor_pixel_pitch_m,
        "frames": [f.record for f in frames],
        "warnings": report.warnings,
    }
    if depth is not None:
        d = depth.stream.depth
        view = "aif" if depth.stream.registered_to_dslr else "realsense"
        realsense = RealSenseInfo("realsense_depth.npy", {"fx": d.fx, "fy": d.fy, "cx": d.cx, "cy": d.cy}, "m", view)
        depth_array = depth.depth_m
        capture["realsense"] = {
            **depth.metadata(),
            "valid_count_file": "raw/realsense_valid_count.npy",
            "color_file": None if depth.color is None else "raw/realsense_color.png",
        }
        if view == "realsense" and settings.calibration is None:
            report.warnings.append(
                "RealSense depth is in its own view and rig.toml names no calibration: the server cannot score "
                "this scene until a rig-calib file is added"
            )
    info = SceneInfo(
        id=scene_id,
        name=name,
        captured_at=datetime.now(timezone.utc).isoformat(timespec="seconds"),
        lens=LensInfo(settings.focal_length_m, focus, settings.sensor_pixel_pitch_m * aif.linear.downsample),
        frames=tuple(infos),
        realsense=realsense,
        calibration=settings.calibration,
        extra={"capture": capture},
    )
    return Scene(info=info, frames={f.record["file"]: f.rgb for f in frames}, realsense_depth_m=depth_array)
