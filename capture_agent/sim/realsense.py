"""A simulated RealSense behind the depth-camera interface: the scene's true depth, noised like a D435."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
from scipy import ndimage

from capture_agent.realsense import Intrinsics, StreamInfo
from capture_agent.sim.scene import SimScene
from defocus_common.sample import linear_to_srgb8

DEPTH_SCALE_M = 0.001


class SimulatedRealSense:
    """Depth frames of a :class:`SimScene` in the DSLR's own view, as z16 at 1 mm units.

    Noise grows with the square of the distance, as for a stereo camera: σ(z) = ``rms_at_1m_m`` · z²
    (2 mm at 1 m, 8 mm at 2 m: inside the D435's < 2 % at 2 m). Holes: where the source had no
    measurement, a band along depth edges (stereo occlusion), and a few random dropouts per frame.
    """

    def __init__(
        self, scene: SimScene, *, rms_at_1m_m: float = 0.002, dropout: float = 0.02, edge_jump_m: float = 0.10,
        seed: int = 1,
    ) -> None:  # fmt: skip
        self.scene = scene
        self.rms_at_1m_m = rms_at_1m_m
        self.dropout = dropout
        self._rng = np.random.default_rng(seed)
        depth = scene.depth_m
        gy, gx = np.abs(np.diff(depth, axis=0, append=depth[-1:])), np.abs(np.diff(depth, axis=1, append=depth[:, -1:]))
        edges = ndimage.binary_dilation((gy > edge_jump_m) | (gx > edge_jump_m), iterations=1)
        self.holes = edges | ~scene.measured

    def start(self) -> StreamInfo:
        w, h = self.scene.size
        s = self.scene
        intr = Intrinsics(w, h, s.fx, s.fy, s.cx, s.cy)
        return StreamInfo(
            description="Simulated RealSense (DSLR view)", depth_scale_m=DEPTH_SCALE_M, depth=intr, color=intr,
            depth_to_color=None, registered_to_dslr=True,
        )  # fmt: skip

    def depth_frames(self, count: int) -> Iterator[np.ndarray]:
        z = self.scene.depth_m.astype(np.float64)
        for _ in range(count):
            noisy = z + self._rng.normal(0.0, 1.0, z.shape) * self.rms_at_1m_m * z * z
            units = np.clip(np.round(noisy / DEPTH_SCALE_M), 0, 65535).astype(np.uint16)
            units[self.holes | (self._rng.random(z.shape) < self.dropout)] = 0
            yield units

    def color_image(self) -> np.ndarray:
        """What the colour camera sees: the scene, sRGB-encoded (it shares the DSLR's view here)."""
        return linear_to_srgb8(self.scene.radiance)

    def stop(self) -> None:
        return None
