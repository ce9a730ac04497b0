"""The whole simulated rig in one call: camera, RealSense and the capture settings that go with them."""

from __future__ import annotations

import dataclasses

from capture_agent.capture import CaptureSettings
from capture_agent.rig import BracketConfig
from capture_agent.sim.camera import SimulatedCamera
from capture_agent.sim.realsense import RealSensePose, SimulatedRealSense, default_pose
from capture_agent.sim.scene import SimScene


def simulated_rig(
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
) -> tuple[SimulatedCamera, SimulatedRealSense | None, CaptureSettings]:
    """A simulated DSLR (and RealSense) looking at ``scene``, and settings whose sensor is the simulated one.

    The working resolution is the scene's own (the simulated sensor has twice as many pixels per axis).
    The RealSense sits at ``realsense_pose`` (default :func:`default_pose`, a hot-shoe mount) and the
    settings carry the rig calibration that goes with it, exactly; ``realsense_in_dslr_view`` puts it
    in the DSLR's own view instead (depth registered to the AIF frame, no calibration needed).
    """
    camera = SimulatedCamera(
        scene, focal_length_m, focus_distance_m, report_focus=report_focus, latency_s=latency_s,
        pixel_pitch_m=pixel_pitch_m, seed=seed,
    )  # fmt: skip
    depth, calibration = None, None
    if realsense:
        pose = None if realsense_in_dslr_view else (realsense_pose or default_pose(scene))
        depth = SimulatedRealSense(scene, pose=pose, seed=seed + 1)
        if pose is not None:
            w, h = scene.size
            sensor = scene.camera.scaled_to((2 * w, 2 * h))
            calibration = pose.calibration(sensor)
    settings = CaptureSettings(
        bracket=dataclasses.replace(bracket, working_resolution=None),
        focal_length_m=focal_length_m,
        focus_distance_m=focus_distance_m,
        sensor_pixel_pitch_m=camera.sensor_pixel_pitch_m,
        realsense_frames=realsense_frames,
        calibration=calibration,
    )
    return camera, depth, settings
