"""Synthetic scenes for solver tests: a real texture (the TUM frame) on a known depth, blurred by the numpy
simulator (an implementation independent of the solver's forward model), the AIF at f/22 included."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from capture_agent.sim.optics import render_defocus as sim_render
from defocus_common.energy import energy_factor
from defocus_common.lens import PAPER_LENS
from defocus_common.sample import load_sample_scene
from defocus_common.scene import FrameInfo, LensInfo, RealSenseInfo, Scene, SceneInfo, write_scene
from defocus_common.solve_options import SolveOptions, SolveRequest

LENS = LensInfo(PAPER_LENS.focal_length_m, PAPER_LENS.focus_distance_m, PAPER_LENS.pixel_pitch_m)
AIF_F, AIF_T = 22.0, 0.5


def texture(height: int, width: int) -> np.ndarray:
    """A [H, W, 3] float32 linear crop of the shipped TUM colour frame (centre)."""
    rgb = load_sample_scene().rgb_linear
    top, left = (rgb.shape[0] - height) // 2, (rgb.shape[1] - width) // 2
    return np.ascontiguousarray(rgb[top : top + height, left : left + width])


def slanted_plane(height: int, width: int, near_m: float, far_m: float) -> np.ndarray:
    """Depth rising linearly from ``near_m`` at the left edge to ``far_m`` at the right edge."""
    return np.tile(np.linspace(near_m, far_m, width, dtype=np.float32), (height, 1))


def blur(sharp: np.ndarray, depth_m: np.ndarray, f_number: float) -> np.ndarray:
    """``sharp`` [H, W, 3] as the scene's lens at ``f_number`` sees it at ``depth_m`` (the simulator's scatter)."""
    return sim_render(sharp, depth_m, LENS.at(f_number)).astype(np.float32)


def make_scene(sharp: np.ndarray, depth_m: np.ndarray, f_numbers=(8.0,), *, realsense: bool = True) -> Scene:
    """A scene whose frames, the f/22 AIF and the blurred ones, are rendered from the radiance ``sharp`` at
    ``depth_m`` by the simulator's defocus alone (no diffraction, and the scene says so); RealSense depth = the
    truth."""
    frames = [FrameInfo("aif.npy", AIF_F, AIF_T, 100.0, "aif", 1.0)]
    arrays = {"aif.npy": blur(sharp, depth_m, AIF_F)}
    aif = sharp
    for n in f_numbers:
        exposure = AIF_T * (n / AIF_F) ** 2
        name = f"f{n:g}.npy"
        frames.append(FrameInfo(name, n, exposure, 100.0, "blurred", energy_factor(exposure, n, AIF_T, AIF_F)))
        arrays[name] = blur(aif, depth_m, n)
    rs = (
        RealSenseInfo("realsense_depth.npy", {"fx": 525.0, "fy": 525.0, "cx": 160.0, "cy": 120.0})
        if realsense
        else None
    )
    info = SceneInfo(
        id="synthetic-1",
        name="synthetic",
        captured_at="2026-12-13T10:00:00+00:00",
        lens=LENS,
        frames=tuple(frames),
        realsense=rs,
        diffraction=False,
    )
    return Scene(info=info, frames=arrays, realsense_depth_m=depth_m.astype(np.float32) if realsense else None)


def write_test_scene(root: Path, aif: np.ndarray, depth_m: np.ndarray, f_numbers=(8.0,), **kwargs) -> Path:
    return write_scene(root, make_scene(aif, depth_m, f_numbers, **kwargs))


class SceneFolders:
    """What the job queue asks of its scene store, over folders the test wrote: ``require_scene`` (by (rig, scene
    id), or one folder for every job), ``check_result_room`` (no quota: always room) and the ``result_bytes`` the
    queue installs."""

    def __init__(self, folders: dict[tuple[str, str], Path] | Path) -> None:
        self.folders = folders
        self.result_bytes = lambda rig: 0

    def require_scene(self, rig: str, scene_id: str) -> Path:
        return self.folders if isinstance(self.folders, Path) else self.folders[(rig, scene_id)]

    def check_result_room(self, rig: str, scene_id: str) -> None:
        pass


def refined(iterations: int) -> SolveRequest:
    """A weight-free solve that runs ``iterations`` refinement steps, no early stop: a job that takes a while."""
    return SolveRequest(SolveOptions(iterations=iterations, dfd_refine=True, early_stop_patience=10**6))
