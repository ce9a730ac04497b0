"""Depth from defocus without a learned prior: a cost volume over inverse-depth hypotheses.

For each hypothesis u = 1/d (the CoC is linear in 1/d), every blurred frame is scored against the AIF by
the cross-convolution residual (:mod:`depth_server.optics.cross_residual`)

    r = h(c_b(d)) ⊛ I_aif − h(c_aif(d)) ⊛ I_b,

zero at the true depth of a patch of constant depth for *any* PSF (both sides are h_b ⊛ h_aif ⊛ sharp):
no fitted relative kernel, and the AIF's own defocus (its CoC is N_b/N_aif of the blurred frame's) is
exact. r² is divided by ‖h_b‖² + ‖h_aif‖², the residual's noise variance over the images' (white noise
in both), so that the expected cost of pure noise is the same at every hypothesis and more blur is not
preferred for being smoother (Zhou, Lin & Nayar, ICCV 2009; Favaro & Soatto's orthogonal operators).
With the AIF taken as a pinhole image (``aif_lens=None``, the paper's model) h_aif is a delta. The
convolutions are FFTs with zero padding: exactly the scatter model for a constant depth, borders
included. The cost is the channel mean of the normalised r², averaged over a box around each pixel (or
edge-aware, by a guided filter whose guide is the AIF), summed over the frames by their weights.

Sub-hypothesis depth without locking to the hypotheses: every kink of every kernel (a CoC at which a
ring of pixels starts or stops gaining weight, :meth:`RadialPSF.kinks_px`) is a hypothesis, and between
two kinks they are evenly spaced. There the disc's weights and their sum S are linear in c, so
S_b·S_aif·r is exactly a quadratic in 1/d: three hypotheses of a piece interpolate it, and with it the
aggregated cost anywhere between them (from the aggregated products of the three residuals), which is
sampled finely with its exact noise normalisation; the lowest point of that curve over the whole range
is each pixel's depth. (A parabola through three costs is not the curve's shape; the rim makes it
piecewise.) Each pixel then takes the result of the best fitting window centred within SHIFT_PX of it (or
FAR_SHIFT_PX, where that fits clearly better), so that near a depth edge its window lies on its own side.
Everything streams over the hypotheses: memory is O(H·W) whatever their number; a large frame goes by tiles, and from
COARSE_MIN_PIXELS coarse to fine, each tile over the hypotheses a half-resolution pass puts its pixels at
(:mod:`.volume_tiles`).

Confidence comes from the cost curve: its curvature at the best hypothesis against the cost itself,
and the uniqueness of the minimum (the best cost against the lowest one two or more hypotheses after the best).
:func:`~.volume_depth.cost_volume_depth` fills the least confident pixels from their neighbours and median filters
(wider where the surface is smooth). The hypotheses are :mod:`.hypotheses`', the per-hypothesis cost is
:mod:`.scorer`'s (shared with the polish, :mod:`.polish`).
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from defocus_common.errors import InputError
from defocus_common.solve_options import AGGREGATIONS
from depth_server.solver import volume_tiles
from depth_server.solver.filters import aggregate
from depth_server.solver.frames import DefocusInputs, Stopped
from depth_server.solver.hypotheses import FAR_LIMIT_M, MAX_HYPOTHESES, Hypotheses, coc_slope_px, depth_of_inverse
from depth_server.solver.scorer import PAIRS, SAMPLES_PER_STEP, Scorer, lagrange, plan_scoring, refine_made
from depth_server.solver.volume_tiles import Band, bands, halved, plan_tiles, tile_scorers, tile_size, upsampled

SHIFT_PX = 1  # each pixel takes the best fitting of the windows centred within this many pixels of it
FAR_SHIFT_PX, FAR_SHIFT_GAIN = 3, 0.3
"""A window centred up to FAR_SHIFT_PX away is taken instead where its cost is under 1 − FAR_SHIFT_GAIN of the best
within SHIFT_PX: at a depth edge a 7 px window must move 3 px to lie on one side, and a mixed window fits far worse
(the benchmark frames' RMSE 0.287 → 0.229 m on TUM's). On a plane the costs of nearby windows differ by noise alone,
and the lowest of more of them is a biased pick: taken without the gain, a plane at 2.5 m by f/22 + f/8 came out
0.60 % off instead of 0.27 %."""


@dataclass(frozen=True)
class CostVolumeResult:
    """depth_m, inverse_depth (1/m), confidence: [1, 1, H, W]; bounds_m the hypotheses' depth range."""

    depth_m: torch.Tensor
    inverse_depth: torch.Tensor
    confidence: torch.Tensor
    hypotheses: int
    bounds_m: tuple[float, float]
    seconds: float
    aggregation: str = "box"
    step_px: float = 0.25
    """The largest change of any lens's CoC from one hypothesis to the next, px (grown past the one asked for
    where the range would otherwise need more than MAX_HYPOTHESES)."""
    notes: tuple[str, ...] = ()
    """What a person should know about how this volume was built (a step grown to fit the hypotheses' cap)."""
    cost: torch.Tensor | None = None
    """[1, 1, H, W]: each pixel's lowest cost (the fit of its best window), what a global fit sums."""
    coarse_hypotheses: int | None = None
    """The half-resolution pass's hypotheses where the volume was built coarse to fine, else None."""
    swept_share: float = 1.0
    """The pixel-hypotheses swept (tiles' margins included) over those of every hypothesis at every pixel."""
    side_margin: torch.Tensor | None = None
    """[1, 1, H, W] where the hypotheses cover both sides of the focus distance (side "both"), else None:
    (far − near) / max(far, near) of each side's lowest cost, in [−1, 1]: > 0 where the near side fits better."""

    def describe(self) -> dict[str, object]:
        return {
            "hypotheses": self.hypotheses,
            "step_px": round(self.step_px, 4),
            "bounds_m": [self.bounds_m[0], self.bounds_m[1] if math.isfinite(self.bounds_m[1]) else None],  # None: ∞
            "aggregation": self.aggregation,
            "seconds": round(self.seconds, 3),
            **({"coarse_to_fine": {"half_resolution_hypotheses": self.coarse_hypotheses,
                                   "swept_share": round(self.swept_share, 3)}}
               if self.coarse_hypotheses is not None else {}),
        }  # fmt: skip


class _Stream:
    """The hypotheses' residuals in order, aggregated: for each new hypothesis k, the square of every frame's scaled
    residual, and its products with the residuals of k−1 and k−2, summed over the frames and aggregated. Keeps the
    last two hypotheses' residuals and the last three's aggregated products (memory O(H·W))."""

    def __init__(
        self, scorer: Scorer, u: torch.Tensor, aggregate: Callable[[torch.Tensor], torch.Tensor], curve: bool = True
    ) -> None:
        self.scorer, self.u, self.aggregate, self.curve = scorer, u, aggregate, curve
        self.recent: list[list[torch.Tensor]] = []  # the scaled residuals of the last two hypotheses, per frame
        self.squares: list[torch.Tensor] = []  # the aggregated squares of the last three [1, 1, H, W], and the
        self.crossed: list[torch.Tensor] = []  # products of neighbours one and two apart (of the last two)
        self.previous_weights: torch.Tensor | None = None

    def combined(self, pairs: list[tuple[torch.Tensor, torch.Tensor]], weights: torch.Tensor) -> torch.Tensor:
        """Σ_j ρ_j·mean_c(a_j·b_j) [1, 1, H, W] over the frames j, ρ_j = frame j's noise weight (``weights`` [F], of
        :meth:`Scorer.noise_weights` where a and b lie) over frame 0's. Every frame's CoC is a fixed multiple of
        frame 0's, so ρ_j barely changes along a piece: the frames are summed before aggregation, and only frame 0's
        weight is followed exactly along the curve."""
        ratios = (weights / weights[0]).tolist()
        out = None
        for ratio, (a, b) in zip(ratios, pairs, strict=True):  # a fused multiply-add a channel: 8× a mean a frame
            share = ratio / a.shape[1]
            for c in range(a.shape[1]):
                x, y = a[:, c : c + 1], b[:, c : c + 1]
                out = torch.mul(x, y).mul_(share) if out is None else out.addcmul_(x, y, value=share)
        assert out is not None
        return out

    def push(self, k: int) -> torch.Tensor:
        """Take hypothesis ``k`` (the next one); its noise-normalised cost [1, 1, H, W]. Without ``curve`` only that
        cost: no products with the hypotheses before, no residuals kept."""
        u, noise_weights = self.u, self.scorer.noise_weights
        current = self.scorer.scaled_residuals(u[k : k + 1])
        weights_k = noise_weights(u[k : k + 1])[:, 0]
        square = self.combined([(r, r) for r in current], weights_k)
        if not self.curve:
            return float(weights_k[0]) * self.aggregate(square)
        products = [square]
        if self.recent:
            midway = noise_weights((u[k - 1 : k] + u[k : k + 1]) / 2)[:, 0]
            products.append(self.combined(list(zip(self.recent[-1], current, strict=True)), midway))
        if len(self.recent) == 2:
            products.append(self.combined(list(zip(self.recent[-2], current, strict=True)), self.previous_weights))
        aggregated = self.aggregate(torch.cat(products, dim=1))
        self.recent = [*self.recent[-1:], current]
        self.squares = [*self.squares[-2:], aggregated[:, :1]]
        self.crossed = [*self.crossed[-1:], aggregated[:, 1:]]
        self.previous_weights = weights_k
        return float(weights_k[0]) * self.squares[-1]

    def gram(self) -> torch.Tensor:
        """[1, 6, H, W]: the aggregated products of the last three hypotheses' residuals, in the order of PAIRS."""
        squares, crossed = self.squares, self.crossed
        return torch.cat([*squares, crossed[0][:, :1], crossed[1][:, 1:2], crossed[1][:, :1]], dim=1)

    def segment_minimum(self, k: int, first: float) -> tuple[torch.Tensor, torch.Tensor]:
        """The lowest point of the cost curve interpolated through hypotheses k−2, k−1, k (one piece) over t ∈
        [``first``, 2] (t counts hypotheses from k−2), sampled finely with its exact noise normalisation: its value
        and t, each [1, 1, H, W]."""
        u, gram = self.u, self.gram()
        h, w = gram.shape[-2:]
        t = torch.linspace(first, 2.0, round((2.0 - first) * SAMPLES_PER_STEP) + 1, dtype=torch.float64)
        basis = lagrange(t)  # [S, 3]
        noise = self.scorer.noise_weights(u[k - 2] + t * (u[k - 1] - u[k - 2]))[0]  # [S]
        columns = torch.stack([(1.0 if i == m else 2.0) * basis[:, i] * basis[:, m] * noise for i, m in PAIRS], 1)
        columns, flat = columns.to(gram.device, gram.dtype), gram[0].flatten(1)
        value, where = refine_made(lambda block: columns @ flat[:, block], t, h * w, flat.element_size())
        return value.reshape(1, 1, h, w), where.reshape(1, 1, h, w)


class _BestHypothesis:
    """Per pixel, over the hypotheses so far: the lowest cost and its index, the costs beside it (left, right) and
    the second, which the confidence reads: the lowest cost met two or more hypotheses after the best of its time.
    The slope down to the best is not counted (a curve that falls to its last hypothesis has none: uniqueness 1); where
    the best jumps two or more hypotheses ahead, the curve has two minima and the new best is its own second
    (uniqueness 0, so the pixel is filled from its neighbours: counted as the best it replaced instead, the plane at
    1.6 m by f/22 + f/8 had 3.8 mm RMSE, not 3.2)."""

    def __init__(self, like: torch.Tensor) -> None:
        self.best = torch.full_like(like, math.inf)
        self.index = torch.zeros(like.shape, device=like.device, dtype=torch.long)
        self.left, self.right, self.second = (torch.full_like(like, math.inf) for _ in range(3))
        self.previous_cost: torch.Tensor | None = None

    def update(self, k: int, cost: torch.Tensor) -> None:
        self.right = torch.where(self.index == k - 1, cost, self.right)
        far_from_best = self.index <= k - 2  # the best so far is an earlier hypothesis
        self.second = torch.where(far_from_best, torch.minimum(self.second, cost), self.second)
        better = cost < self.best
        self.left = torch.where(better, self.previous_cost if self.previous_cost is not None else math.inf, self.left)
        self.right = torch.where(better, math.inf, self.right)
        self.index = torch.where(better, k, self.index)
        self.best = torch.where(better, cost, self.best)
        self.previous_cost = cost

    def parabola_minimum(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The lowest point of the parabola through each pixel's best hypothesis and the two beside it: its value and
        position (the best's index plus at most half a hypothesis, float64), each [1, 1, H, W]; the best itself where
        a neighbour is missing (the end of a run) or the costs do not bend upward there."""
        left, best, right = self.left, self.best, self.right
        bend = left - 2.0 * best + right
        usable = torch.isfinite(bend) & (bend > 0)
        half = 0.5 * (left - right)
        shift = torch.where(usable, half / torch.where(usable, bend, 1.0), 0.0)
        return torch.where(usable, best - 0.5 * half * shift, best), self.index.double() + shift.double()


def _step_notes(taken_px: float, asked_px: float, largest_coc: float) -> tuple[str, ...]:
    if taken_px <= asked_px * (1 + 1e-9):
        return ()
    return (
        f"the cost volume stepped {taken_px:.2f} px of CoC between depth hypotheses instead of {asked_px:g} px: CoCs "
        f"reach {largest_coc:.0f} px on this depth range and it holds at most {MAX_HYPOTHESES} hypotheses, so its "
        "depth is coarser; narrow the range (dfd_near_m, dfd_far_m) or solve at a lower resolution",
    )


def _best_of_shifted_windows(lowest: torch.Tensor, *fields: torch.Tensor) -> list[torch.Tensor]:
    """Each pixel's ``fields`` taken from the pixel within SHIFT_PX of it whose window fits best (lowest cost), or
    within FAR_SHIFT_PX where that one fits better by FAR_SHIFT_GAIN: near a depth edge, a window wholly on the
    pixel's own side of it."""
    flat = lowest.flatten()
    index = _lowest_within(lowest, SHIFT_PX)
    further = _lowest_within(lowest, FAR_SHIFT_PX)
    index = torch.where(flat[further] < (1.0 - FAR_SHIFT_GAIN) * flat[index], further, index)
    return [x.flatten().gather(0, index).reshape(x.shape) for x in (lowest, *fields)]


def _lowest_within(cost: torch.Tensor, reach: int) -> torch.Tensor:
    """[H·W]: the flat index of the pixel within ``reach`` px (a square) of each pixel of ``cost`` [1, 1, H, W] where
    it is lowest."""
    _, pick = F.max_pool2d(-cost.float(), 2 * reach + 1, 1, reach, return_indices=True)
    return pick.flatten()


def _sweep(
    scorer: Scorer, hypotheses: Hypotheses, runs: list[Band], aggregate: Callable[[torch.Tensor], torch.Tensor],
    focus_index: int | None, tick: Callable[[int], None], curve: bool = True,
) -> list[torch.Tensor]:  # fmt: skip
    """Stream over each run of hypotheses (first and last indices of ``hypotheses``, ascending) on ``scorer``'s frame
    (or crop). Per pixel: the lowest point of the interpolated cost curve (the depth; without ``curve`` of the
    parabola through the best hypothesis and its neighbours) and its value, the best hypothesis and the costs beside
    it (for the confidence), and with ``focus_index`` each side's lowest cost. ``tick(k)`` before hypothesis k."""
    u = hypotheses.inverse_depth
    tracked: _BestHypothesis | None = None
    for first, last in runs:
        stream = _Stream(scorer, u, aggregate, curve)
        starts = hypotheses.breaks | {first}  # a run's first hypothesis starts its first piece
        for k in range(first, last + 1):
            tick(k)
            cost = stream.push(k)
            if tracked is None:
                tracked = _BestHypothesis(cost)
                lowest, position = torch.full_like(cost, math.inf), torch.zeros_like(cost)
                per_side = [torch.full_like(cost, math.inf), torch.full_like(cost, math.inf)]  # far, near
            if k == first:
                tracked.previous_cost = None  # the hypothesis before is not swept
            if not curve and focus_index is not None:
                near = int(k > focus_index)
                per_side[near] = torch.minimum(per_side[near], cost)
            if curve and k >= first + 2 and k - 1 not in hypotheses.breaks:
                # (k−2, k−1, k) lie in one piece: they interpolate its segment [k−1, k], and [k−2, k−1] too when
                # that is the piece's first.
                value, where = stream.segment_minimum(k, 0.0 if k - 2 in starts else 1.0)
                lower = value < lowest
                lowest = torch.where(lower, value, lowest)
                position = torch.where(lower, (k - 2) + where, position)
                if focus_index is not None:
                    near = int(k > focus_index)
                    per_side[near] = torch.minimum(per_side[near], value)
            tracked.update(k, cost)
    assert tracked is not None  # a run holds three hypotheses at least
    if not curve:
        lowest, position = tracked.parabola_minimum()
    return [lowest, position, tracked.best, tracked.left, tracked.right, tracked.second, *per_side]


def cost_volume(
    inputs: DefocusInputs,
    *,
    aggregation: str = "box",
    window: int = 7,
    guided_eps: float = 1e-4,
    step_px: float = 0.25,
    should_stop: Callable[[], bool] | None = None,
    progress: Callable[[int, int], None] | None = None,
    coarse_to_fine: bool | None = None,
    curve: bool = True,
) -> CostVolumeResult:
    """Per-pixel depth from ``inputs``' blurred frames and AIF (all [1, C, H, W], linear, energy-normalised), each
    frame's share of the cost its weight.

    Args:
        aggregation: ``"guided"`` (guided filter, the AIF's luminance as guide) or ``"box"``; ``window`` px.
        step_px: the largest change of any lens's CoC between two hypotheses (grown where the range needs more
            than MAX_HYPOTHESES; a note says so).
        should_stop: asked before every hypothesis of every tile; True raises :class:`Stopped` (a cancelled job).
        progress: ``progress(done, total)`` after every hypothesis of every tile (of the half-resolution pass first,
            then of this one's).
        coarse_to_fine: sweep each tile only over the hypotheses a half-resolution pass puts its pixels in
            (:mod:`.volume_tiles`); None: where the frame has COARSE_MIN_PIXELS. Never on both sides of the focus.
        curve: each pixel's depth at the lowest point of its interpolated cost curve; False: of the parabola through
            its best hypothesis and the two beside it (the textbook sub-hypothesis estimate, which needs neither the
            products of neighbouring hypotheses nor the curve's sampling: what the half-resolution pass takes, whose
            depth only places the bands).
    """
    if aggregation not in AGGREGATIONS:
        raise InputError(f"aggregation must be one of {AGGREGATIONS}, got {aggregation!r}")
    start = time.perf_counter()
    aif = inputs.aif
    device, dtype = aif.device, aif.dtype
    h, w = aif.shape[-2:]
    if coarse_to_fine is None:
        coarse_to_fine = h * w >= volume_tiles.COARSE_MIN_PIXELS
    coarse_to_fine = coarse_to_fine and inputs.side != "both"  # a coarse side may be the wrong one: both swept whole

    # 1. Hypotheses, every kernel's reach, the tiles and the hypotheses each sweeps.
    plan = plan_scoring(inputs, step_px)
    hypotheses = plan.hypotheses
    u = hypotheses.inverse_depth
    n = len(u)
    margin = window  # the aggregation's reach (a guided filter's box is subsampled, so twice its half-width)
    tiles = plan_tiles(h, w, margin, tile_size(h * w, coarse_to_fine))
    runs, coarse_hypotheses = [[(0, n - 1)]] * len(tiles), None
    if coarse_to_fine:
        rough = cost_volume(halved(inputs), aggregation=aggregation, window=window, guided_eps=guided_eps,
                            step_px=step_px, should_stop=should_stop, progress=progress, curve=False)  # fmt: skip
        slope = coc_slope_px(inputs.kernel_lenses)
        runs = bands(tiles, hypotheses, upsampled(rough.inverse_depth, h, w), slope, FAR_SHIFT_PX + 1)
        coarse_hypotheses = rough.hypotheses
    total, done = sum(last - first + 1 for tile_runs in runs for first, last in tile_runs), 0
    swept = sum(tile.region_pixels * (last - first + 1) for tile, tile_runs in zip(tiles, runs, strict=True)
                for first, last in tile_runs)  # fmt: skip
    guide = aggregation_guide(aif) if aggregation == "guided" else None
    # with both sides, the focus distance is a break: no piece straddles it, and a piece ending at or before it
    # lies on the far side (u ≤ 1/F)
    focus_index = _focus_index(u, inputs) if inputs.side == "both" else None

    # 2. Sweep each tile on its crop, keep the tile's part of the fields.
    fields: list[torch.Tensor] = []  # each as its sweep gives it (the position is float64, as the samples' t)

    def tick(k: int) -> None:
        nonlocal done
        if should_stop is not None and should_stop():
            raise Stopped(f"stopped at hypothesis {k} of {n}")
        if progress is not None and done:
            progress(done, total)
        done += 1

    for (tile, scorer), tile_runs in zip(tile_scorers(inputs, plan, tiles), runs, strict=True):
        region_guide = None if guide is None else tile.region(guide)
        tile_fields = _sweep(scorer, hypotheses, tile_runs, functools.partial(aggregate, guide=region_guide,
                             window=window, eps=guided_eps), focus_index, tick, curve)  # fmt: skip
        rows, cols = tile.inner()
        fields = fields or [torch.empty((1, 1, h, w), device=device, dtype=part.dtype) for part in tile_fields]
        for whole, part in zip(fields, tile_fields, strict=True):
            whole[..., tile.rows, tile.cols] = part[..., rows, cols]
    if progress is not None:
        progress(done, total)

    # 3. Each pixel from its best fitting window nearby; depth and confidence.
    lowest, position, best, left, right, second, far_cost, near_cost = _best_of_shifted_windows(*fields)
    side_margin = None
    if focus_index is not None:
        side_margin = ((far_cost - near_cost) / torch.maximum(far_cost, near_cost).clamp_min(1e-30)).nan_to_num(0.0)
    index = position.floor().long().clamp(0, n - 2)
    nodes = u.to(device)
    inverse = (nodes[index] + (position - index) * (nodes[index + 1] - nodes[index])).clamp(float(u[0]), float(u[-1]))
    depth = torch.where(inverse > 1.0 / FAR_LIMIT_M, 1.0 / inverse.clamp_min(1e-300), FAR_LIMIT_M)
    curvature = left - 2.0 * best + right
    finite = torch.isfinite(curvature) & (curvature > 0)
    sharpness = torch.where(finite, curvature / (best + 1e-12), torch.zeros_like(best))
    uniqueness = torch.where(torch.isfinite(second), 1.0 - best / second.clamp_min(1e-20), torch.ones_like(best))
    confidence = (sharpness / (1.0 + sharpness)) * uniqueness.clamp(0.0, 1.0)
    bounds = sorted((float(depth_of_inverse(u[0])), float(depth_of_inverse(u[-1]))))
    return CostVolumeResult(
        depth_m=depth.to(dtype),
        inverse_depth=inverse.to(dtype),
        confidence=confidence.to(dtype),
        hypotheses=n,
        bounds_m=(bounds[0], bounds[1] if float(u[0]) > 0 else math.inf),
        seconds=time.perf_counter() - start,
        aggregation=aggregation,
        step_px=hypotheses.step_px,
        notes=_step_notes(hypotheses.step_px, step_px, plan.largest_coc),
        cost=lowest.to(dtype),
        coarse_hypotheses=coarse_hypotheses,
        swept_share=swept / (h * w * n),
        side_margin=None if side_margin is None else side_margin.to(dtype),
    )


def aggregation_guide(aif: torch.Tensor) -> torch.Tensor:
    """The guided filter's guide: the AIF's ([1, C, H, W]) luminance [1, 1, H, W], scaled to a peak of 1."""
    guide = aif.mean(dim=1, keepdim=True)
    return guide / guide.amax().clamp_min(1e-12)


def _focus_index(u: torch.Tensor, inputs: DefocusInputs) -> int | None:
    """The index of the hypothesis at the bracket's focus distance (a break of side "both"'s hypotheses); None where
    the depth range lies on one side of it (the user's bounds)."""
    at = 1.0 / inputs.focus_distance_m
    if not float(u[0]) < at < float(u[-1]):
        return None
    index = int(torch.argmin((u - at).abs()))
    if not math.isclose(float(u[index]), at, rel_tol=1e-9):
        raise AssertionError("side 'both': the focus distance must be one of the hypotheses")
    return index
