"""The whole simulated rig in one call: camera, RealSense and the capture settings that go with them."""

from __future__ import annotations

import dataclasses

from capture_agent.capture import CaptureSettings
from capture_agent.rig import BracketConfig
from capture_agent.sim.camera import SimulatedCamera
from capture_agent.sim.realsense import SimulatedRealSense
from capture_agent.sim.scene import SimScene


def simulated_rig(
    scene: SimScene,
    focal_length_m: float,
    focus_distance_m: float,
    bracket: BracketConfig,
    *,
    realsense: bool = True,
    realsense_frames: int = 60,
    report_focus: bool = True,
    latency_s: float = 0.0,
    seed: int = 0,
) -> tuple[SimulatedCamera, SimulatedRealSense | None, CaptureSettings]:
    """A simulated DSLR (and RealSense) looking at ``scene``, and settings whose sensor is the simulated one.

    The working resolution is the scene's own (the simulated sensor has twice as many pixels per axis).
    """
    camera = SimulatedCamera(
        scene, focal_length_m, focus_distance_m, report_focus=report_focus, latency_s=latency_s, seed=seed
    )
    settings = CaptureSettings(
        bracket=dataclasses.replace(bracket, working_resolution=None),
        focal_length_m=focal_length_m,
        focus_distance_m=focus_distance_m,
        sensor_pixel_pitch_m=camera.sensor_pixel_pitch_m,
        realsense_frames=realsense_frames,
    )
    depth = SimulatedRealSense(scene, seed=seed + 1) if realsense else None
    return camera, depth, settings
