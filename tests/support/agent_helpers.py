"""Shared pieces of the capture-agent tests: small simulated scenes and DNG files."""

from __future__ import annotations

from datetime import datetime

import numpy as np

from capture_agent.rig import BracketConfig
from capture_agent.sim.dng import DngExif, write_dng
from capture_agent.sim.scene import SimScene, make_sim_scene
from capture_agent.sim.sensor import SensorModel

TAKEN_AT = datetime(2026, 12, 13, 10, 0, 0)


def flat_scene(h: int = 32, w: int = 48, level: float = 0.5, depth_m: float = 1.6) -> SimScene:
    """A flat grey scene at one depth: blur leaves it unchanged away from the borders."""
    return make_sim_scene(np.full((h, w, 3), level, np.float32), np.full((h, w), depth_m, np.float32), fx=500.0)


def textured_scene(h: int = 48, w: int = 64, seed: int = 0) -> SimScene:
    rng = np.random.default_rng(seed)
    rgb = rng.uniform(0.05, 0.9, (h, w, 3)).astype(np.float32)
    depth = np.linspace(1.0, 2.5, w, dtype=np.float32)[None].repeat(h, 0)
    depth[:4, :6] = 0.0  # a hole in the "measured" depth
    return make_sim_scene(rgb, depth, fx=260.0)


def dng_bytes(mosaic: np.ndarray, sensor: SensorModel | None = None, **exif) -> bytes:
    sensor = sensor or SensorModel()
    values = dict(
        f_number=8.0, exposure_s=1 / 30, iso=100, focal_length_m=0.05, focus_distance_m=0.8, taken_at=TAKEN_AT
    )
    values.update(exif)
    return write_dng(
        mosaic,
        black_level=sensor.black_level,
        white_level=sensor.white_level,
        as_shot_neutral=sensor.as_shot_neutral(),
        exif=DngExif(**values),
    )


BRACKET = BracketConfig(
    iso=100.0, f_numbers=(22.0, 8.0), base_f_number=22.0, base_exposure_s=0.25, working_resolution=None
)
