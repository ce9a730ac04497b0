"""One scene from the rig: bracket the DSLR, average the RealSense, decode, normalise, write to the spool.

The camera thread captures while this thread decodes the previous frame (a queue of one frame:
bounded memory). Every RAW file is on disk, fsync'd, before it is decoded, so a kill at any point
loses nothing captured; the scene appears in the spool's pending/ by one rename once complete.
"""

from __future__ import annotations

import contextlib
import queue
import shutil
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from capture_agent.bracket import PlannedFrame, plan_bracket, run_bracket
from capture_agent.camera.base import Camera
from capture_agent.frames import (
    Frame,
    Notes,
    Stated,
    Taken,
    assemble_scene,
    frame_entry,
    process_frame,
    raw_file_name,
    write_scene_folder,
)
from capture_agent.realsense import DepthCamera, DepthCapture, capture_depth
from capture_agent.rig import CaptureSettings
from capture_agent.spool import Spool
from defocus_common.files import write_atomic

SATURATED_LIMIT = 0.005
"""A frame with more than this fraction of saturated pixels is flagged."""
UNDEREXPOSED_LEVEL = 0.02
"""A frame whose 99th-percentile level (before normalisation, 1 = white) is below this is flagged."""
RAW_ESTIMATE_BYTES = 64 * 2**20
"""Space reserved per RAW file before the first one shows its real size."""


@dataclass
class CaptureReport:
    """What happened: the scene folder, warnings for a person to read, and timings in seconds."""

    scene_dir: Path
    scene_id: str
    warnings: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    frames: list[dict[str, Any]] = field(default_factory=list)
    """Each frame as stored (:func:`~capture_agent.frames.frame_entry`)."""


Progress = Callable[[str, int, int], None]
"""progress(stage, done, total): stage is 'capture', 'decode' or 'realsense'."""


def left_by_interrupt(spool: Spool, before: set[Path]) -> str:
    """What Ctrl-C left of a capture, in words: its frames kept in .partial/, or nothing (a capture folder that
    holds no file is removed). ``before``: the .partial/ folders there before the capture began."""
    kept = []
    for folder in set(spool.state().partial) - before:
        files = [p for p in folder.rglob("*") if p.is_file()]
        if files:
            kept.append(f"{folder} ({len(files)} files)")
        else:
            shutil.rmtree(folder, ignore_errors=True)
    if not kept:
        return "stopped before any frame was captured; nothing was kept"
    return f"stopped; what was captured is kept in {', '.join(kept)}"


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


@contextlib.contextmanager
def new_scene_folder(folder: Path) -> Iterator[Path]:
    """A scene folder that must not exist yet, removed again when the block fails: it is the block's own, so a
    failed capture leaves nothing in the way of the next try."""
    if folder.exists():
        raise FileExistsError(f"{folder}: already exists; -o names a new scene folder")
    try:
        yield folder
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise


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
    warnings: Sequence[str] = (),
) -> CaptureReport:
    """Capture one scene into ``folder`` (new or empty; RAW files go to ``folder/raw/`` as they arrive);
    ``warnings`` start the report's (and the scene's) list."""
    notify = progress or (lambda stage, done, total: None)
    t0 = time.monotonic()
    plan = plan if plan is not None else plan_bracket(settings.bracket, camera.choices())
    folder.mkdir(parents=True, exist_ok=True)
    if any(p.name != "raw" or any(p.iterdir()) for p in folder.iterdir()):
        raise FileExistsError(f"{folder} is not empty; a capture never overwrites anything")
    (folder / "raw").mkdir(exist_ok=True)
    report = CaptureReport(scene_dir=folder, scene_id=scene_id, warnings=list(warnings))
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

    shots: queue.Queue[Taken | BaseException | None] = queue.Queue(maxsize=1)
    stop = threading.Event()  # set when decoding failed: the camera stops after the frame it is taking

    def hand_over(item: Taken | BaseException | None) -> None:
        while not stop.is_set():
            try:
                shots.put(item, timeout=0.1)
                return
            except queue.Full:
                continue

    def camera_job() -> None:
        try:
            for i, (planned, reported, shot) in enumerate(run_bracket(camera, plan, report.warnings.append)):
                suffix = Path(shot.filename).suffix.lower() or ".raw"
                step = None if planned.focus_step is None else planned.focus_step.direction
                raw_file = raw_file_name(i + 1, planned.f_number, suffix, step)
                write_atomic(folder / raw_file, shot.data)
                notify("capture", i + 1, len(plan))
                stated = Stated(reported.f_number, reported.exposure_s, reported.iso, "the camera",
                                record_key="reported_by_camera")  # fmt: skip
                hand_over(Taken(planned.role, shot.data, raw_file, shot.filename, stated, asdict(planned),
                                focus_step=step))  # fmt: skip
                if stop.is_set():
                    return
                if check_space is not None and i + 1 < len(plan):
                    check_space((len(plan) - i - 1) * len(shot.data))
            hand_over(None)
        except BaseException as error:
            hand_over(error)

    camera_thread = threading.Thread(target=camera_job, name="camera", daemon=True)
    camera_thread.start()

    frames: list[Frame] = []
    notes = Notes(report.warnings)
    try:
        while (item := shots.get()) is not None:
            if isinstance(item, BaseException):
                raise item
            frames.append(
                process_frame(item, frames[0] if frames else None, settings.bracket.working_resolution, notes)
            )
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

    scene = assemble_scene(scene_id, name, settings.scene_settings(), frames, depth, notes,
                           diffraction=camera.diffraction)  # fmt: skip
    report.frames = [frame_entry(f) for f in frames]
    write_scene_folder(folder, scene, depth)
    report.timings["total_s"] = time.monotonic() - t0
    return report
