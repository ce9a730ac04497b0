"""The cost volume's per-pixel estimate made a depth map: unconfident pixels filled from their neighbours, then a
separable median, wider where the surface is smooth (and where that is, which the polish reads)."""

from __future__ import annotations

import torch

from depth_server.solver.cost_volume import CostVolumeResult
from depth_server.solver.filters import box_filter, separable_median
from depth_server.solver.filters import quantile as quantile_of

FILL_QUANTILE = 0.1
SMOOTH_TOLERANCE = 0.3
SMOOTH_STEP = 4  # the wide median and both fits are smooth fields: taken at every 4th pixel, interpolated


def fill_unconfident(
    inverse_depth: torch.Tensor, confidence: torch.Tensor, quantile: float = FILL_QUANTILE
) -> torch.Tensor:
    """Replace the least confident ``quantile`` of the pixels by the confidence-weighted mean inverse depth of
    the confident ones around them, in windows growing until one holds any ([1, 1, H, W] in and out).

    Textureless regions have no defocus cue; their cost curves are flat and their minima arbitrary (often
    the last hypothesis, at infinity). Averaging in inverse depth keeps far values from dominating."""
    threshold = quantile_of(confidence.float(), quantile).to(confidence.dtype)
    trusted = confidence >= threshold
    weight = torch.where(trusted, confidence, torch.zeros_like(confidence)).to(torch.float64)
    filled = inverse_depth.to(torch.float64).clone()
    done = trusted.clone()
    window = 15
    while not bool(done.all()) and window < 2 * max(inverse_depth.shape[-2:]):
        num, den = box_filter(weight * inverse_depth, window), box_filter(weight, window)
        new = (den > 1e-12) & ~done
        filled = torch.where(new, num / den.clamp_min(1e-300), filled)
        done |= new
        window = 2 * window + 1
    return filled.to(inverse_depth.dtype)


def cost_volume_depth(estimate: CostVolumeResult, median_px: int, smooth_px: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The estimator's inverse depth (1/m, [1, 1, H, W]): unconfident pixels filled from their neighbours, then
    a ``median_px`` separable median, which removes wrong minima (isolated or in patches of a few pixels), averages
    the noise of the rest and keeps edges; and where the surface is smooth ([1, 1, H, W], bool).

    Where the surface is smooth at a larger scale the ``smooth_px`` median (if wider) is taken instead: where it
    explains the filled depth around a pixel (the ``median_px`` median of |filled − that median|) within
    SMOOTH_TOLERANCE of how well the narrow one does, nothing between the two scales is lost by it, and its value
    is quieter (on a plane at 1.6 m, RMSE 4.2 mm against 15.7 mm); at edges, small objects and bending surfaces the
    wide median fits worse and the narrow one is kept (the benchmark frames' AbsRel is unchanged or lower)."""
    filled = fill_unconfident(estimate.inverse_depth, estimate.confidence)
    nowhere = torch.zeros_like(filled, dtype=torch.bool)
    if median_px <= 1:
        return filled, nowhere
    narrow = separable_median(filled, median_px)
    if smooth_px <= median_px:
        return narrow, nowhere
    wide = separable_median(filled, smooth_px, SMOOTH_STEP)
    narrow_fit = separable_median((filled - narrow).abs(), median_px, SMOOTH_STEP)
    wide_fit = separable_median((filled - wide).abs(), median_px, SMOOTH_STEP)
    smooth = wide_fit <= (1 + SMOOTH_TOLERANCE) * narrow_fit
    return torch.where(smooth, wide, narrow), smooth
