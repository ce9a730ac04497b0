"""The whole simulated rig in one call: camera, RealSense and the capture settings that go with them.

Each builder is named for its callers: :func:`simulated_rig_for_scene` (any :class:`SimScene`: the demo, the
benchmarks, the tests), :func:`simulated_rig_for_capture` (rig.toml's rig behind ``capture --simulate`` and the
field page) and :func:`simulated_rig_for_request` (what ``capture-agent simulate`` is asked, a
:class:`SimulateRequest`)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from capture_agent.raw import DEFAULT_MAX_MEGAPIXELS
from capture_agent.rig import BracketConfig, CaptureSettings, FocusStep, Rig
from capture_agent.sim.body import BodyModel
from capture_agent.sim.camera import SimulatedCamera, check_bracket
from capture_agent.sim.realsense import RealSensePose, SimulatedRealSense, default_pose
from capture_agent.sim.scene import SimScene, load_rgbd, make_sim_scene, sample_frame_size, sample_sim_scene
from defocus_common.calibration import parse_calibration
from defocus_common.errors import InputError
from defocus_common.scene import LensInfo


def simulated_rig_for_scene(
    scene: SimScene,
    focal_length_m: float,
    focus_distance_m: float,
    bracket: BracketConfig,
    *,
    realsense: bool = True,
    realsense_pose: RealSensePose | None = None,
    realsense_in_dslr_view: bool = False,
    realsense_frames: int = 60,
    report_focus: bool = True,
    latency_s: float = 0.0,
    pixel_pitch_m: float | None = None,
    seed: int = 0,
    body: BodyModel | None = None,
) -> tuple[SimulatedCamera, SimulatedRealSense | None, CaptureSettings]:
    """A simulated DSLR (and RealSense) looking at ``scene``, and settings whose sensor is the simulated one;
    ``body`` what the DSLR does beyond the ideal (default: nothing, :meth:`BodyModel.ideal`).

    The working resolution is the scene's own (the simulated sensor has twice as many pixels per axis).
    The RealSense sits at ``realsense_pose`` (default :func:`default_pose`, a hot-shoe mount) and the
    settings carry the rig calibration that goes with it, exactly; ``realsense_in_dslr_view`` puts it
    in the DSLR's own view instead (depth registered to the AIF frame, no calibration needed).
    """
    camera = SimulatedCamera(
        scene, focal_length_m, focus_distance_m, report_focus=report_focus, latency_s=latency_s,
        pixel_pitch_m=pixel_pitch_m, seed=seed, body=body,
    )  # fmt: skip
    depth, calibration = None, None
    if realsense:
        pose = None if realsense_in_dslr_view else (realsense_pose or default_pose(scene))
        depth = SimulatedRealSense(scene, pose=pose, seed=seed + 1)
        if pose is not None:
            w, h = scene.size
            sensor = scene.camera.scaled_to((2 * w, 2 * h))
            calibration = parse_calibration(pose.calibration(sensor))
    settings = CaptureSettings(
        bracket=dataclasses.replace(bracket, working_resolution=None),
        lens=LensInfo(focal_length_m, focus_distance_m, camera.sensor_pixel_pitch_m),
        realsense_frames=realsense_frames,
        calibration=calibration,
    )
    return camera, depth, settings


def simulated_rig_for_capture(
    rig: Rig, say: Callable[[str], None] = print
) -> tuple[SimulatedCamera, SimulatedRealSense | None, CaptureSettings]:
    """The simulated rig with rig.toml's lens, bracket and RealSense, looking at the shipped RGB-D frame
    (``capture --simulate``) through the DSLR body (:meth:`BodyModel.dslr`: what a real body does to a bracket);
    a working resolution larger than the frame is said and left out."""
    resolution = rig.bracket.working_resolution
    native = sample_frame_size()
    if resolution is not None and (resolution[0] > native[0] or resolution[1] > native[1]):
        say(f"note: the simulated rig's frame is {native[0]}×{native[1]}; capturing at that instead of "
            f"bracket.working_resolution {resolution[0]}×{resolution[1]}")  # fmt: skip
        resolution = None
    scene = sample_sim_scene(resolution)
    # The simulated sensor has twice the frame's pixels per axis: rig.toml's pitch is the sensor's, so the
    # frame's CoCs in pixels are those of the rig at half its sensor's resolution.
    camera, depth, settings = simulated_rig_for_scene(
        scene, rig.lens.focal_length_m, rig.lens.focus_distance_m, rig.bracket, realsense=rig.realsense_enabled,
        realsense_frames=rig.realsense_frames, pixel_pitch_m=2.0 * rig.lens.pixel_pitch_m, body=BodyModel.dslr(),
    )  # fmt: skip
    if rig.calibration_file is not None:  # the rig's own file wins over the simulator's exact one
        settings = dataclasses.replace(settings, calibration=rig.calibration())
    return camera, depth, settings


@dataclass(frozen=True)
class SimulateRequest:
    """What ``capture-agent simulate`` is asked for. ``color``/``depth`` an RGB-D pair (None: the shipped TUM
    frame) with the colour image's pinhole ``fx``…``cy`` in pixels (``fy`` default ``fx``, centre default the
    image's); ``resolution`` (width, height); the lens in metres; the bracket's ``f_numbers`` (the largest the
    AIF) at ``iso``, ``base_exposure_s`` at the largest; the RealSense at ``realsense_at`` (metres, DSLR axes)
    rotated by ``realsense_rotation_deg`` (a rotation vector), or in the DSLR's own view, or left out; ``body``
    what the simulated DSLR does beyond the ideal; ``focus_step`` one focus move and one more frame after the
    bracket (None: none)."""

    focal_length_m: float
    focus_m: float
    f_numbers: Sequence[float]
    color: Path | None = None
    depth: Path | None = None
    depth_scale: float | None = None
    max_megapixels: float = DEFAULT_MAX_MEGAPIXELS
    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    resolution: tuple[int, int] | None = None
    iso: float = 100.0
    base_exposure_s: float = 0.25
    pixel_pitch_m: float | None = None
    realsense: bool = True
    realsense_at: Sequence[float] = (0.03, -0.07, 0.0)
    realsense_rotation_deg: Sequence[float] = (1.0, -1.5, 0.5)
    realsense_in_dslr_view: bool = False
    seed: int = 0
    body: BodyModel = field(default_factory=BodyModel.dslr)
    focus_step: FocusStep | None = None


def simulated_rig_for_request(
    sim: SimulateRequest,
) -> tuple[SimulatedCamera, SimulatedRealSense | None, CaptureSettings, list[str]]:
    """The simulated rig :class:`SimulateRequest` asks for, and the notes a person should read (a crop, say)."""
    if (sim.color is None) != (sim.depth is None):
        raise InputError("--color and --depth go together (leave both out for the shipped TUM frame)")
    notes = []
    if sim.color is None:
        scene = sample_sim_scene(sim.resolution)
    else:
        if sim.fx is None:
            raise InputError("--fx (focal length of the colour image in pixels) is required with --color")
        rgb, depth_m = load_rgbd(sim.color, sim.depth, sim.depth_scale, sim.max_megapixels)
        scene = make_sim_scene(rgb, depth_m, sim.fx, sim.fy, sim.cx, sim.cy, sim.resolution)
        h, w = rgb.shape[:2] if sim.resolution is None else sim.resolution[::-1]
        if scene.size != (w, h):
            notes.append(
                f"the image is {w}×{h}; cropped to {scene.size[0]}×{scene.size[1]} (the Bayer mosaic needs even "
                "sizes): ground truth from the uncropped depth no longer lines up on the last row/column"
            )
    check_bracket(sim.f_numbers, "--f-numbers")
    bracket = BracketConfig(sim.iso, tuple(sim.f_numbers), max(sim.f_numbers), sim.base_exposure_s, None,
                            sim.focus_step)  # fmt: skip
    if len(sim.realsense_at) != 3 or len(sim.realsense_rotation_deg) != 3:
        raise InputError("--realsense-at and --realsense-rotation-deg take three numbers each")
    pose = RealSensePose.mounted(sim.realsense_at, sim.realsense_rotation_deg, default_pose(scene).intrinsics)
    camera, depth, settings = simulated_rig_for_scene(
        scene, sim.focal_length_m, sim.focus_m, bracket, realsense=sim.realsense, realsense_pose=pose,
        realsense_in_dslr_view=sim.realsense_in_dslr_view, seed=sim.seed, pixel_pitch_m=sim.pixel_pitch_m,
        body=sim.body,
    )  # fmt: skip
    return camera, depth, settings, notes
