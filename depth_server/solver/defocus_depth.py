"""The weight-free depth before any refinement: the cost volume (:mod:`.cost_volume`), its per-pixel estimate made
a depth map (:mod:`.volume_depth`), and the polish where that map is smooth (:mod:`.polish`)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch

from defocus_common.lens import ThinLens
from defocus_common.solve_options import SolveOptions
from depth_server.optics.diffraction import Diffraction
from depth_server.solver.cost_volume import CostVolumeResult, cost_volume
from depth_server.solver.focus_step import bracket_coc_per_diopter_px, side_map
from depth_server.solver.folded_volume import folded_cost_volume
from depth_server.solver.frames import BlurredFrame, DefocusInputs
from depth_server.solver.heap import release_freed_memory
from depth_server.solver.hypotheses import FAR_LIMIT_M, resolved_side
from depth_server.solver.polish import polish_inverse_depth
from depth_server.solver.volume_depth import cost_volume_depth


@dataclass(frozen=True)
class DefocusEstimate:
    """The weight-free depth before any refinement: ``volume`` the cost volume's per-pixel result, ``depth_m`` its
    depth (unconfident pixels filled, median filtered; [1, 1, H, W] in metres) within ``bounds_m`` (far capped at
    FAR_LIMIT_M); ``inputs`` what the volume and the polish read."""

    volume: CostVolumeResult
    depth_m: torch.Tensor
    bounds_m: tuple[float, float]
    inputs: DefocusInputs
    side: torch.Tensor | None = None
    """[1, 1, H, W] uint8 (:func:`~.focus_step.side_map`) where the volume covered both sides of the focus distance."""


def estimate_depth(
    aif: torch.Tensor,
    frames: Sequence[BlurredFrame],
    options: SolveOptions,
    aif_lens: ThinLens | None,
    should_stop: Callable[[], bool] | None = None,
    progress: Callable[[int, int], None] | None = None,
    diffraction: Diffraction | None = None,
) -> DefocusEstimate:
    """The cost volume over the frames and its depth; :class:`Stopped` when ``should_stop`` says so;
    ``progress(done, hypotheses)`` after each hypothesis; ``diffraction`` part of every frame's PSF (None: none).
    A focus-stepped frame's lens must already hold its fitted focus distance (:func:`~.focus_step.fit_focus_step`)."""
    # what the volume and the polish read: the same frames and depth range
    side = resolved_side(options.side, any(f.focus_step is not None for f in frames))
    inputs = DefocusInputs(aif, tuple(frames), aif_lens, side, options.dfd_near_m, options.dfd_far_m,
                           options.psf, diffraction)  # fmt: skip
    coarse_to_fine = {"auto": None, "on": True, "off": False}[options.dfd_coarse_to_fine]
    build = folded_cost_volume if side == "both" and any(f.focus_step for f in frames) else cost_volume
    volume = build(inputs, aggregation=options.dfd_aggregation, should_stop=should_stop, progress=progress,
                   coarse_to_fine=coarse_to_fine)  # fmt: skip
    release_freed_memory()  # the volume's temporaries and shared spectra, before the polish's peak
    lo, hi = volume.bounds_m[0], min(volume.bounds_m[1], FAR_LIMIT_M)
    inverse, smooth = cost_volume_depth(volume, options.dfd_median_px, options.dfd_smooth_px,
                                        inputs.focus_distance_m, bracket_coc_per_diopter_px(inputs))  # fmt: skip
    if options.dfd_polish_px > 1 and bool(smooth.any()):
        inverse = polish_inverse_depth(inputs, inverse, smooth, window=options.dfd_polish_px,
                                       smooth_px=options.dfd_smooth_px, should_stop=should_stop)  # fmt: skip
    depth = 1.0 / inverse.clamp(1.0 / hi, 1.0 / lo)
    sides = None if volume.side_margin is None else side_map(depth, volume.side_margin, inputs.focus_distance_m)
    return DefocusEstimate(volume, depth, (lo, hi), inputs, sides)
