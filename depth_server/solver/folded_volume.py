"""The cost volume over both sides of the focus, from the bracket's volume folded at the focus distance.

The bracket's frames share one focus distance F and the blur is c = k·|u − 1/F| (u = 1/d), so the bracket's cost is
the same at 1/F + m and 1/F − m: a volume over both sides computes every cost twice. The bracket's volume over the
defocus m alone (one side, over the wider of the two sides' ranges) gives each pixel's m and its confidence; the
focus-stepped frame, whose blur k₂·|u − 1/F₂| differs on the two sides, is then scored at each pixel's two mirrored
depths 1/F ± m, and the side whose joint cost is lower is the pixel's (:func:`folded_cost_volume`). Near the focus,
where the bracket barely blurs and the stepped frame blurs most, the volume of all the frames over both sides within a
narrow band of F gives the depth where it fits better. The polish (:mod:`.polish`) then scores the bracket, and the
stepped frame too near the focus.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import replace

import torch

from depth_server.solver.cost_volume import CostVolumeResult, aggregation_guide, cost_volume
from depth_server.solver.filters import aggregate
from depth_server.solver.frames import DefocusInputs
from depth_server.solver.hypotheses import FAR_LIMIT_M, coc_slope_px, depth_bounds_m
from depth_server.solver.polish import tile_costs

SCORING_STEP_PX = 0.5
"""The hypotheses' step when a frame is scored at given depths (:func:`costs_at`): three hypotheses of a piece
interpolate its residual exactly, so the step sets only how finely the noise weights are tabulated."""
FOCUS_BAND_PX = 2.0
"""Where the widest bracket frame's CoC is under this (px) the bracket measures little and the stepped frame's blur
(k₂·|Δ|, 3–5 px) most: there the volume of all the frames over both sides gives the depth, where its cost is the
lower (the TUM frame focused at its median depth: AbsRel 0.049 → 0.029, against 0.024 for that volume everywhere;
the side right on 99.9 % of the judged pixels, against 98.8 %). A 4 px band took as long as that volume everywhere.
Half the fitted step either side of F instead (the same 2 px at 0.2 D and 640×480, 5 px at 1600×1200) took the step
scene at 1600×1200 from 1.36× its oracle's AbsRel to 1.07× and the TUM frame from 0.036 to 0.030, but at 640×480 and
0.26 D (2.6 px) the TUM frame's side right from 99.79 % to 98.96 % and the step from 1.05× to 1.19×."""


def costs_at(
    inputs: DefocusInputs, targets: torch.Tensor, window: int, *, guide: torch.Tensor | None = None,
    eps: float = 1e-4, should_stop: Callable[[], bool] | None = None,
) -> torch.Tensor:  # fmt: skip
    """[J, 1, H, W]: the noise-normalised cost of ``inputs``' frames at each pixel's inverse depths ``targets``
    ([J, 1, H, W], 1/m), aggregated over ``window`` px around it as the cost volume aggregates (a box, or the guided
    filter with ``guide``); by :func:`~.polish.tile_costs`' tiles, each computing the residuals its own pixels reach."""
    j, _, h, w = targets.shape
    cost = torch.empty((j, 1, h, w), dtype=inputs.aif.dtype, device=targets.device)
    everywhere = torch.ones((1, 1, h, w), dtype=torch.bool, device=targets.device)
    for at, part in tile_costs(inputs, lambda at: targets[at], everywhere, SCORING_STEP_PX, should_stop):
        cost[at] = part
    return torch.cat([aggregate(part, guide, window, eps) for part in cost.split(1)])


def folded_cost_volume(
    inputs: DefocusInputs,
    *,
    aggregation: str = "box",
    window: int = 7,
    guided_eps: float = 1e-4,
    should_stop: Callable[[], bool] | None = None,
    progress: Callable[[int, int], None] | None = None,
    coarse_to_fine: bool | None = None,
    step_px: float = 0.25,
    bracket: CostVolumeResult | None = None,
    stepped_costs: torch.Tensor | None = None,
) -> CostVolumeResult:
    """The cost volume of ``inputs`` (side "both", exactly one focus-stepped frame at its fitted lens) as
    :func:`~.cost_volume.cost_volume` gives it, its ``side_margin`` set: the bracket's volume over each pixel's defocus
    m = |u − 1/F| (its depth, confidence and cost on the side chosen), and the side whose joint cost (the bracket's
    at m, the stepped frame's at 1/F ± m, by the frames' weights) is lower. A side whose depth lies outside the range
    is not chosen. Within FOCUS_BAND_PX of the widest bracket CoC either side of F, the volume of all the frames
    (depth, confidence, side margin) where its cost is the lower. Arguments as :func:`~.cost_volume.cost_volume`'s;
    coarse to fine applies to the bracket's volume (one side); ``progress`` counts each of the two volumes.
    ``bracket``: the volume of :func:`folded_bracket` where it is at hand (it does not depend on the step);
    ``stepped_costs``: the focus-stepped frame's own cost at that volume's mirrored depths (:func:`mirrored_depths`)
    where at hand (the fit's, from tables: :class:`~.stepped_table.SteppedCosts`)."""
    start = time.perf_counter()
    stepped = inputs.stepped_frames
    if inputs.side != "both" or len(stepped) != 1:
        raise ValueError(f"a folded volume needs side 'both' and one focus-stepped frame, got side {inputs.side!r} "
                         f"and {len(stepped)}")  # fmt: skip
    at, u_near, u_far = _inverse_range(inputs)
    volume = bracket or cost_volume(folded_bracket(inputs), aggregation=aggregation, window=window,
                                    guided_eps=guided_eps, should_stop=should_stop, progress=progress,
                                    coarse_to_fine=coarse_to_fine, step_px=step_px)  # fmt: skip
    guide = aggregation_guide(inputs.aif) if aggregation == "guided" else None
    assert volume.cost is not None  # every volume keeps its lowest cost
    mirrored, joint = mirrored_costs(inputs, volume, volume.cost, window, guide=guide, eps=guided_eps,
                                     should_stop=should_stop, own=stepped_costs)  # fmt: skip
    valid = torch.isfinite(joint)
    near_cost, far_cost = joint[:1], joint[1:]
    nearer = near_cost < far_cost
    margin = ((far_cost - near_cost) / torch.maximum(far_cost, near_cost).clamp_min(1e-30)).nan_to_num(0.0)
    margin = torch.where(valid[:1] & ~valid[1:], 1.0, torch.where(valid[1:] & ~valid[:1], -1.0, margin))
    dtype = inputs.aif.dtype
    inverse = torch.where(nearer, mirrored[:1], mirrored[1:])
    cost = torch.minimum(near_cost, far_cost)
    # near the focus, the volume of all the frames over both sides, where it fits better
    band = FOCUS_BAND_PX / coc_slope_px(inputs.bracket.lenses)  # diopters
    narrow = replace(inputs, near_m=1.0 / min(at + band, u_near),
                     far_m=1.0 / (at - band) if at - band > u_far else inputs.far_m)  # fmt: skip
    close = cost_volume(narrow, aggregation=aggregation, window=window, guided_eps=guided_eps,
                        should_stop=should_stop, progress=progress, step_px=step_px)  # fmt: skip
    confidence = volume.confidence
    if close.cost is not None and close.side_margin is not None:  # None: the range holds one side of F alone
        better = close.cost.double() < cost
        inverse = torch.where(better, close.inverse_depth.double(), inverse)
        margin = torch.where(better, close.side_margin.double(), margin)
        confidence = torch.where(better, close.confidence, confidence)
        cost = torch.minimum(cost, close.cost.double())
    inverse = inverse.to(dtype)
    return replace(
        volume,
        depth_m=torch.where(inverse > 1.0 / FAR_LIMIT_M, 1.0 / inverse.clamp_min(1e-300), FAR_LIMIT_M).to(dtype),
        inverse_depth=inverse,
        confidence=confidence,
        bounds_m=depth_bounds_m(inputs.focus_distance_m, "both", inputs.near_m, inputs.far_m),
        seconds=time.perf_counter() - start,
        cost=cost.to(dtype),
        side_margin=margin.clamp(-1.0, 1.0).to(dtype),
    )


def folded_bracket(inputs: DefocusInputs) -> DefocusInputs:
    """``inputs``' bracket (the focus-stepped frame left out) over each pixel's defocus m = |u − 1/F|, from 0 to the
    wider of the two sides' ranges: its volume's ``inverse_depth`` is 1/F + m (side "near")."""
    at, u_near, u_far = _inverse_range(inputs)
    widest = max(u_near - at, at - u_far)
    return replace(inputs.bracket, side="near", near_m=1.0 / (at + widest), far_m=None)


def mirrored_depths(inputs: DefocusInputs, bracket: CostVolumeResult) -> tuple[torch.Tensor, torch.Tensor]:
    """Each pixel's two mirrored depths 1/F ± m, m its defocus in ``bracket`` (the volume of :func:`folded_bracket`):
    [2, 1, H, W] (1/m, float64; near first), and whether each lies within ``inputs``' range ([2, 1, H, W] bool)."""
    at, u_near, u_far = _inverse_range(inputs)
    defocus = (bracket.inverse_depth.double() - at).clamp(0.0, max(u_near - at, at - u_far))
    mirrored = torch.cat([at + defocus, at - defocus])
    return mirrored, torch.cat([mirrored[:1] <= u_near * (1 + 1e-12), mirrored[1:] >= u_far * (1 - 1e-12)])


def mirrored_costs(
    inputs: DefocusInputs, bracket: CostVolumeResult, bracket_cost: torch.Tensor, window: int, *,
    guide: torch.Tensor | None = None, eps: float = 1e-4, should_stop: Callable[[], bool] | None = None,
    own: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
    """Each pixel's two mirrored depths (:func:`mirrored_depths`) and the joint cost of ``inputs``' frames there:
    [2, 1, H, W] each (1/m, float64; near first), the cost inf where the depth lies outside ``inputs``' range. The
    joint cost is the bracket's ``bracket_cost`` ([1, 1, H, W], alike on either side) and the focus-stepped frame's
    ``own`` at each depth ([2, 1, H, W]; None: :func:`costs_at`), by the frames' weights."""
    mirrored, valid = mirrored_depths(inputs, bracket)
    stepped = inputs.stepped_frames
    share = inputs.stepped_share
    if own is None:
        own = costs_at(replace(inputs, frames=stepped, side="both"), mirrored, window, guide=guide, eps=eps,
                       should_stop=should_stop)  # fmt: skip
    joint = (1.0 - share) * bracket_cost.double() + share * own.double()
    return mirrored, torch.where(valid, joint, math.inf)


def _inverse_range(inputs: DefocusInputs) -> tuple[float, float, float]:
    """1/F, and the nearest and farthest inverse depths (1/m) of ``inputs``' range over both sides of F."""
    lo_d, hi_d = depth_bounds_m(inputs.focus_distance_m, "both", inputs.near_m, inputs.far_m)
    return 1.0 / inputs.focus_distance_m, 1.0 / lo_d, 0.0 if math.isinf(hi_d) else 1.0 / hi_d
