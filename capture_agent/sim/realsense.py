"""A simulated RealSense behind the depth-camera interface: the scene's true depth, noised like a D435."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from capture_agent.realsense import Intrinsics, StreamInfo
from capture_agent.sim.scene import SimScene
from defocus_common.camera import PinholeCamera, RigidTransform
from defocus_common.reproject import reproject_depth
from defocus_common.sample import linear_to_srgb8

DEPTH_SCALE_M = 0.001


@dataclass(frozen=True)
class RealSensePose:
    """Where the RealSense sits on the rig (``from_dslr``: X_rs = R · X_dslr + t, metres) and its intrinsics."""

    from_dslr: RigidTransform
    intrinsics: Intrinsics

    @classmethod
    def mounted(
        cls, position_m: tuple[float, float, float], rotation_deg: tuple[float, float, float], intrinsics: Intrinsics
    ) -> RealSensePose:
        """A RealSense whose centre is at ``position_m`` in DSLR coordinates (x right, y down, z forward),
        turned by the rotation vector ``rotation_deg`` (axis × angle, degrees)."""
        return cls(RigidTransform.mounted(position_m, rotation_deg), intrinsics)

    def calibration(self, dslr: PinholeCamera) -> dict:
        """The rig calibration file a perfect ``rig-calib`` run would write for this rig."""
        from defocus_common.calibration import calibration_document

        return calibration_document(
            dslr.to_json(), self.intrinsics.camera.to_json(), self.from_dslr, source="simulated rig (exact)"
        )


class SimulatedRealSense:
    """Depth frames of a :class:`SimScene` as z16 at 1 mm units.

    Without a ``pose`` the depth is in the DSLR's own view (registered, ``view: aif``); with one, the
    true depth is carried into the RealSense by the same z-buffered projection the server's evaluation
    uses (nearest surface wins), so scenes exercise the whole alignment path. Noise grows with the
    square of the distance, as for a stereo camera: σ(z) = ``rms_at_1m_m`` · z² (2 mm at 1 m, 8 mm at
    2 m: inside the D435's < 2 % at 2 m). Holes: where the source had no measurement, where no surface
    projects, a band along depth edges (stereo occlusion), and a few random dropouts per frame.
    """

    def __init__(
        self, scene: SimScene, *, pose: RealSensePose | None = None, rms_at_1m_m: float = 0.002,
        dropout: float = 0.02, edge_jump_m: float = 0.10, seed: int = 1,
    ) -> None:  # fmt: skip
        self.scene, self.pose = scene, pose
        self.rms_at_1m_m = rms_at_1m_m
        self.dropout = dropout
        self._rng = np.random.default_rng(seed)
        measured = np.where(scene.measured, scene.depth_m, 0.0)
        if pose is None:
            self.true_depth_m = measured.astype(np.float32)
        else:
            i = pose.intrinsics
            rays = scene.camera.rays()
            to_rs = pose.from_dslr
            self.true_depth_m = reproject_depth(measured, rays, to_rs.R, to_rs.t, i.camera.K, (i.width, i.height))
        depth = self.true_depth_m
        jump_y = np.abs(np.diff(depth, axis=0, append=depth[-1:]))
        jump_x = np.abs(np.diff(depth, axis=1, append=depth[:, -1:]))
        edges = ndimage.binary_dilation((jump_y > edge_jump_m) | (jump_x > edge_jump_m), iterations=1)
        self.holes = edges | ~(depth > 0)

    def start(self) -> StreamInfo:
        s = self.scene
        if self.pose is None:
            w, h = s.size
            intr = Intrinsics(w, h, s.fx, s.fy, s.cx, s.cy)
            return StreamInfo(
                "Simulated RealSense (DSLR view)", DEPTH_SCALE_M, intr, intr, None, registered_to_dslr=True
            )
        intr = self.pose.intrinsics
        return StreamInfo("Simulated RealSense", DEPTH_SCALE_M, intr, intr, None, registered_to_dslr=False)

    def depth_frames(self, count: int) -> Iterator[np.ndarray]:
        z = self.true_depth_m.astype(np.float64)
        for _ in range(count):
            noisy = z + self._rng.normal(0.0, 1.0, z.shape) * self.rms_at_1m_m * z * z
            units = np.clip(np.round(noisy / DEPTH_SCALE_M), 0, 65535).astype(np.uint16)
            units[self.holes | (self._rng.random(z.shape) < self.dropout)] = 0
            yield units

    def color_image(self) -> np.ndarray | None:
        """What the colour camera sees, where it shares the DSLR's view (None for a posed RealSense)."""
        return linear_to_srgb8(self.scene.radiance) if self.pose is None else None

    def stop(self) -> None:
        return None


def default_pose(scene: SimScene) -> RealSensePose:
    """A RealSense on the hot shoe: 7 cm above and 3 cm right of the lens, slightly turned, with a
    wider field of view (fx = 0.8 × the DSLR's) at the DSLR's working resolution."""
    w, h = scene.size
    intr = Intrinsics(w, h, 0.8 * scene.fx, 0.8 * scene.fy, (w - 1) / 2.0, (h - 1) / 2.0)
    return RealSensePose.mounted((0.03, -0.07, 0.0), (1.0, -1.5, 0.5), intr)
