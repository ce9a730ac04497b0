"""The cost volume's per-pixel estimate made a depth map: unconfident pixels filled from their neighbours, then a
separable median, wider where the surface is smooth (and where that is, which the polish reads).

Over both sides of the focus (a focus-stepped frame) two steps come first. A pixel whose side the volume left
undecided, though its blur is wide enough that the two sides' predictions differ, takes the side of the decided
pixels around it, keeping its own defocus |u − 1/F| (which the bracket measures whatever the side). And a filled
pixel is filled from the trusted pixels of one side only, the side that holds most of their confidence around it."""

from __future__ import annotations

import math
from collections.abc import Iterator

import torch

from depth_server.solver.cost_volume import CostVolumeResult
from depth_server.solver.filters import box_filter, separable_median
from depth_server.solver.filters import quantile as quantile_of

FILL_QUANTILE = 0.1
SIDE_MARGIN = 0.2
"""A pixel's side is decided where one side's lowest cost is below the other's by more than this fraction."""
SIDED_PX = 4.0
"""An undecided pixel takes its side from its decided neighbours where its defocus gives the widest bracket frame a
CoC of at least this much (px). Then the stepped frame's two predictions differ by 2·min(c, k₂·|Δ|), several pixels,
and a pixel that cannot tell them apart has too little texture for its own choice to count (weakly textured blobs
on a step at 1600×1200 came out on the wrong side, 60 % off). Nearer the focus its own weak preference is the better
guess: between 1 and 2 px on the TUM frame it was right nine times out of ten where its neighbours' side was."""
UNDECIDED_WEIGHT = 0.01
"""Over both sides of the focus, an undecided pixel's confidence counts this much of itself in the fill: more of
them fall among the least confident and are filled, from decided pixels where any are near, and they weigh little as
the fill's sources. At the rim of a weakly textured blob the bracket's defocus is near 0 (in focus fits no texture)
and its mirror fits as well, and a fill from those pixels put the blob between the two sides (the step at 1600×1200:
AbsRel 0.0086 → 0.0060, its oracle's 0.0044; at 640×480 0.0068 → 0.0066, at 0.14 and 0.26 D 1.16× and 1.13× its
oracle's → 1.01× and 1.05×, the slant 0.0026 → 0.0024, the TUM frame the same)."""
SMOOTH_TOLERANCE = 0.3
SMOOTH_STEP = 4  # the wide median and both fits are smooth fields: taken at every 4th pixel, interpolated


def fill_unconfident(
    inverse_depth: torch.Tensor, confidence: torch.Tensor, quantile: float = FILL_QUANTILE,
    focus_inverse: float | None = None,
) -> torch.Tensor:  # fmt: skip
    """Replace the least confident ``quantile`` of the pixels by the confidence-weighted mean inverse depth of
    the confident ones around them, in windows growing until one holds any ([1, 1, H, W] in and out). With
    ``focus_inverse`` (1/m: the volume covered both sides of that focus distance) the mean of one side's trusted
    pixels only, the side with the more confidence in the window: across a depth edge through the focus a mean of
    both lies between them, on neither surface.

    Textureless regions have no defocus cue; their cost curves are flat and their minima arbitrary (often
    the last hypothesis, at infinity). Averaging in inverse depth keeps far values from dominating."""
    threshold = quantile_of(confidence.float(), quantile).to(confidence.dtype)
    trusted = confidence >= threshold
    weight = torch.where(trusted, confidence, torch.zeros_like(confidence)).to(torch.float64)
    weights = [weight]
    if focus_inverse is not None:
        near = inverse_depth > focus_inverse
        weights = [torch.where(near, weight, 0.0), torch.where(near, 0.0, weight)]
    filled = inverse_depth.to(torch.float64).clone()
    done = trusted.clone()
    for window in _growing_windows(inverse_depth.shape[-2:]):
        if bool(done.all()):
            break
        sums = [(box_filter(w * inverse_depth, window), box_filter(w, window)) for w in weights]
        num, den = sums[0]
        for other_num, other_den in sums[1:]:  # the side with the more confidence here
            more = other_den > den
            num, den = torch.where(more, other_num, num), torch.where(more, other_den, den)
        new = (den > 1e-12) & ~done
        filled = torch.where(new, num / den.clamp_min(1e-300), filled)
        done |= new
    return filled.to(inverse_depth.dtype)


def _growing_windows(shape: torch.Size) -> Iterator[int]:
    """Box widths 15, 31, 63, … (px), below twice the frame's larger side."""
    window = 15
    while window < 2 * max(shape):
        yield window
        window = 2 * window + 1


def sides_from_neighbours(
    inverse_depth: torch.Tensor, confidence: torch.Tensor, side_margin: torch.Tensor, focus_inverse: float,
    min_defocus: float, bounds: tuple[float, float],
) -> torch.Tensor:  # fmt: skip
    """[1, 1, H, W] inverse depth (1/m): each pixel whose ``side_margin`` (the volume's, [1, 1, H, W]) is within
    SIDE_MARGIN and whose defocus |u − ``focus_inverse``| is at least ``min_defocus`` (1/m) moved to 1/F ± its
    defocus on the side where its decided neighbours hold the more confidence, in windows growing until one holds
    any; within ``bounds`` (the hypotheses' inverse depths, 1/m). Every other pixel as it was."""
    decided = side_margin.abs() > SIDE_MARGIN
    weight = torch.where(decided, confidence, torch.zeros_like(confidence)).to(torch.float64)
    nearer, farther = torch.where(side_margin > 0, weight, 0.0), torch.where(side_margin < 0, weight, 0.0)
    inverse = inverse_depth.to(torch.float64)
    defocus = (inverse - focus_inverse).abs()
    moved = inverse.clone()
    done = decided | (defocus < min_defocus)
    for window in _growing_windows(inverse_depth.shape[-2:]):
        if bool(done.all()):
            break
        near, far = box_filter(nearer, window), box_filter(farther, window)
        new = (near + far > 1e-12) & ~done
        side = torch.where(near > far, focus_inverse + defocus, focus_inverse - defocus).clamp(*bounds)
        moved = torch.where(new, side, moved)
        done |= new
    return moved.to(inverse_depth.dtype)


def cost_volume_depth(
    estimate: CostVolumeResult, median_px: int, smooth_px: int, focus_distance_m: float | None = None,
    coc_per_diopter_px: float | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
    """The estimator's inverse depth (1/m, [1, 1, H, W]): unconfident pixels filled from their neighbours, then
    a ``median_px`` separable median, which removes wrong minima (isolated or in patches of a few pixels), averages
    the noise of the rest and keeps edges; and where the surface is smooth ([1, 1, H, W], bool).

    Where the surface is smooth at a larger scale the ``smooth_px`` median (if wider) is taken instead: where it
    explains the filled depth around a pixel (the ``median_px`` median of |filled − that median|) within
    SMOOTH_TOLERANCE of how well the narrow one does, nothing between the two scales is lost by it, and its value
    is quieter (on a plane at 1.6 m, RMSE 4.2 mm against 15.7 mm); at edges, small objects and bending surfaces the
    wide median fits worse and the narrow one is kept (the benchmark frames' AbsRel is unchanged or lower).

    Where the volume covered both sides of ``focus_distance_m`` (its ``side_margin`` set), undecided pixels first
    take their neighbours' side (:func:`sides_from_neighbours`, from SIDED_PX of the widest bracket frame's CoC:
    ``coc_per_diopter_px`` its px per diopter of defocus), and each side is filled from its own pixels, an undecided
    pixel's confidence counted UNDECIDED_WEIGHT of itself."""
    inverse, focus_inverse = estimate.inverse_depth, None
    if estimate.side_margin is not None and focus_distance_m is not None and coc_per_diopter_px is not None:
        focus_inverse = 1.0 / focus_distance_m
        lo, hi = estimate.bounds_m
        bounds = (1.0 / hi if math.isfinite(hi) else 0.0, 1.0 / lo)
        inverse = sides_from_neighbours(inverse, estimate.confidence, estimate.side_margin, focus_inverse,
                                        SIDED_PX / coc_per_diopter_px, bounds)  # fmt: skip
    confidence = estimate.confidence
    if focus_inverse is not None:
        undecided = estimate.side_margin.abs() <= SIDE_MARGIN
        confidence = torch.where(undecided, UNDECIDED_WEIGHT * confidence, confidence)
    filled = fill_unconfident(inverse, confidence, focus_inverse=focus_inverse)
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
