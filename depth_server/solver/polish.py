"""The polish: where the weight-free depth is smooth, re-estimate it from the frames' cost summed over a window.

Each pixel's own cost minimum gathers on the kinks of the disc's rim; summed over many pixels the cross residual's
minimum is at the true depth. So a local plane through the median's depth is scaled by the factor that fits the
frames best over each window (:func:`polish_inverse_depth`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import replace

import torch

from depth_server.solver.filters import box_filter, local_plane, separable_median
from depth_server.solver.frames import DefocusInputs, Stopped
from depth_server.solver.hypotheses import Hypotheses, coc_slope_px
from depth_server.solver.scorer import SAMPLES_PER_STEP, Scorer, lagrange, plan_scoring, refine_sampled
from depth_server.solver.volume_depth import SMOOTH_STEP
from depth_server.solver.volume_tiles import plan_tiles, tile_scorers

POLISH_SPAN = 0.12  # the offsets reach ±12 % of the inverse depth: a window whose median sits in a textureless
POLISH_SAMPLES = 25  # patch can be that far off, and a span that stops short leaves the window there
POLISH_STEPPED_BAND_PX = 3.0
"""A focus-stepped frame's cost is taken where the window's plane lies within this much of the widest bracket CoC
(px) of the focus distance, where the bracket measures little; beyond it the bracket's alone. ``bench.side_bench`` at
0.2 and 0.26 D: the same AbsRel as with the stepped frame everywhere (TUM 0.029 / 0.030, the step 0.0067 / 0.0076);
without the stepped frame in the polish the TUM frame's is 0.034. A plane at 1.3 m, 3.4 px from the focus at f/4
(``bench.plane_bench --quick --focus-step near:3``), is one depth, so the step it fits is up to 10 % off: polished
with the stepped frame (a 4 px band) it lay 3.2 % short, with the bracket alone 0.5 %."""


def polish_inverse_depth(
    inputs: DefocusInputs,
    inverse: torch.Tensor,
    smooth: torch.Tensor,
    *,
    window: int,
    smooth_px: int,
    step_px: float = 0.25,
    samples: int = POLISH_SAMPLES,
    should_stop: Callable[[], bool] | None = None,
) -> torch.Tensor:
    """Where the depth is ``smooth`` ([1, 1, H, W] bool, of :func:`~.volume_depth.cost_volume_depth`), the inverse
    depth ``inverse`` ([1, 1, H, W], 1/m) re-estimated from ``inputs``' frames' cost summed over each ``window``: the
    :func:`local_plane` through it, scaled by the factor that fits the frames best over the window (each pixel's cost
    taken at its own depth on the scaled plane, the factors ``samples`` steps within 1 ± POLISH_SPAN), then the
    ``smooth_px`` separable median; elsewhere ``inverse`` as it is. Over both sides of the focus (side "both") the
    pixels before and beyond the focus distance each get their own planes and factors.

    Why: each pixel's own minimum gathers on the kinks of the disc's rim (its cost curve has a corner there and noise
    makes the corner the minimum), and a median over such estimates lands on the kink (a plane at 2.5 m, f/22 + f/8:
    +1.8 %). Summed over many pixels, the cost's minimum is at the true depth (the cross residual is exact): the sum
    is what the window takes, without asking the scene to be one plane. Streams over the hypotheses as the volume
    does (the residuals of three hypotheses interpolate any depth of their piece); :class:`Stopped` when
    ``should_stop`` says so."""
    u = plan_scoring(inputs, step_px).hypotheses.inverse_depth
    groups = [smooth]
    if inputs.side == "both":  # a plane through both sides of the focus would carry one side into the other
        nearer = inverse > 1.0 / inputs.focus_distance_m
        groups = [smooth & nearer, smooth & ~nearer]
    base = inverse
    for group in groups:
        base = torch.where(group, local_plane(inverse, group, window).to(inverse.dtype), base)
    offsets = torch.linspace(-POLISH_SPAN, POLISH_SPAN, samples, dtype=torch.float64)  # relative to the plane
    h, w = inverse.shape[-2:]
    cost = polish_costs(inputs, base, offsets, smooth, step_px=step_px, should_stop=should_stop)
    factor = torch.ones((1, 1, h, w), dtype=torch.float64, device=inverse.device)
    for group in groups:  # each group's windows sum its own pixels' costs (0 off the smooth region)
        fit = cost if len(groups) == 1 else cost * group
        # in place, an offset at a time: a full working frame's [samples, 1, H, W] costs are 0.5 GB, the box filter's
        # temporaries are then one offset's, and it runs faster (25 of 2808×1872: 0.8 s against 1.5 s five at a time)
        for part in fit.split(1):
            part.copy_(box_filter(part, window))
        fit.div_(box_filter(group.to(inverse.dtype), window).clamp_min(1e-12))
        _, where = refine_sampled(fit.reshape(samples, h * w), torch.arange(samples, dtype=torch.float64))
        best = 1.0 + (offsets[0] + where.double() * float(offsets[1] - offsets[0])).reshape(1, 1, h, w)
        factor = torch.where(group, best, factor)
    moved = (base.double() * factor).clamp(float(u[0]), float(u[-1])).to(inverse.dtype)
    polished = torch.where(smooth, moved, inverse)
    return torch.where(smooth, separable_median(polished, smooth_px, SMOOTH_STEP), inverse)


def polish_costs(
    inputs: DefocusInputs, base: torch.Tensor, offsets: torch.Tensor, where: torch.Tensor, *, step_px: float = 0.25,
    should_stop: Callable[[], bool] | None = None,
) -> torch.Tensor:  # fmt: skip
    """[J, 1, H, W]: each pixel's noise-normalised cost at the inverse depths ``base`` · (1 + ``offsets``) (``base``
    [1, 1, H, W], 1/m; ``offsets`` [J]) where ``where`` ([1, 1, H, W] bool), 0 elsewhere: of all ``inputs``' frames,
    but with a focus-stepped frame among them, of the bracket alone except where ``base`` lies within
    POLISH_STEPPED_BAND_PX of the widest bracket CoC of the focus distance (there the joint cost, each frame by its
    weight). Beyond that band the bracket decides the depth and the stepped frame's blur adds little to it (scored
    everywhere, it took the step scene's polish at 640×480 from 1.5 to 2.2 s, for the same AbsRel)."""
    stepped = inputs.stepped_frames
    bracket = inputs.bracket
    cost = torch.zeros((len(offsets), 1, *base.shape[-2:]), dtype=inputs.aif.dtype, device=base.device)

    def targets(at: TileIndex) -> torch.Tensor:  # made a tile at a time: a full working frame's are a gigabyte
        return base[at].double() * (1.0 + offsets).to(base.device).reshape(-1, 1, 1, 1)

    for at, part in tile_costs(bracket if stepped else inputs, targets, where, step_px, should_stop):
        cost[at] = part
    if stepped:
        distance = (base.double() - 1.0 / inputs.focus_distance_m).abs() * coc_slope_px(bracket.lenses)
        close = where & (distance <= POLISH_STEPPED_BAND_PX)
        share = inputs.stepped_share
        for at, part in tile_costs(replace(inputs, frames=stepped), targets, close, step_px, should_stop):
            cost[at] = torch.where(close[at], (1.0 - share) * cost[at] + share * part, cost[at])
    return cost


TileIndex = tuple[object, slice, slice]
"""A tile's part of a field [..., H, W]: (..., rows, cols)."""


def tile_costs(
    inputs: DefocusInputs, targets: Callable[[TileIndex], torch.Tensor], where: torch.Tensor, step_px: float,
    should_stop: Callable[[], bool] | None,
) -> Iterator[tuple[TileIndex, torch.Tensor]]:  # fmt: skip
    """Each tile of about POLISH_TILE_PX that holds a pixel of ``where`` ([1, 1, H, W] bool): its index and
    :func:`offset_costs` of ``inputs``' frames there at ``targets(index)`` ([J, 1, h, w] inverse depths, 1/m), the
    tile's residuals from hypotheses ``step_px`` of CoC apart."""
    plan = plan_scoring(inputs, step_px)
    h, w = where.shape[-2:]
    for tile, scorer in tile_scorers(inputs, plan, plan_tiles(h, w, 0, POLISH_TILE_PX)):  # a pixel's cost is its own
        at = (..., tile.rows, tile.cols)
        if bool(where[at].any()):
            yield at, offset_costs(scorer, plan.hypotheses, targets(at), where[at], should_stop)


OFFSET_CHUNK = 1 << 18  # (offset, pixel) pairs scored at once: the temporaries are [C, chunk]
POLISH_TILE_PX = 256  # the polish goes by tiles of about this size: each computes only the residuals of the
# hypotheses its own pixels' offsets reach (640×480: 2 × 2 tiles take 0.46 s, the whole frame 0.66 s), and the memory
# of its (offset, pixel) pairs, 25 per pixel, is a tile's


def offset_costs(
    scorer: Scorer, hypotheses: Hypotheses, targets: torch.Tensor, where: torch.Tensor,
    should_stop: Callable[[], bool] | None,
) -> torch.Tensor:  # fmt: skip
    """[J, 1, H, W]: each pixel's noise-normalised cost (the frames' shares, the channels' mean) at each of its
    inverse depths ``targets`` [J, 1, H, W] (1/m, float64; the scorer's frame or tile, clamped to the hypotheses), from
    the residuals of the three hypotheses of the piece that holds it (computed once each, in order, only where some
    pair needs them: each pair is scored once, by its own triple); only ``where`` ([1, 1, H, W] bool) is scored, 0
    elsewhere."""
    u = hypotheses.inverse_depth
    n, (j, _, h, w) = len(u), targets.shape
    dtype, device = scorer.residual.dtype, targets.device
    pixels = where.flatten().nonzero()[:, 0]
    targets = targets.flatten(1)[:, pixels].double().clamp(float(u[0]), float(u[-1]))  # [J, P]
    # Triple a (hypotheses a, a+1, a+2 of one piece) scores the segment [u_a, u_a+1) when a starts a piece and
    # [u_a+1, u_a+2) when a+1 does not: the segments it interpolates exactly.
    spans = {}
    for a in range(n - 2):
        if a + 1 in hypotheses.breaks and a not in hypotheses.breaks:
            continue  # a piece's last triple: its segment belongs to the triple before
        lo, hi = float(u[a]) if a in hypotheses.breaks else float(u[a + 1]), float(u[a + 2])
        spans[a] = (-math.inf if a == 0 else lo, math.inf if hi >= float(u[-1]) else hi)
    grid = torch.linspace(0.0, 2.0, 2 * SAMPLES_PER_STEP + 1, dtype=torch.float64)
    # each (offset, pixel) pair's triple: the one whose span holds its target (the spans are contiguous, ascending)
    triples = sorted(spans)
    starts = torch.tensor([spans[a][0] for a in triples], dtype=torch.float64, device=device)
    flat = targets.flatten()  # [J·P]: offset-major
    which = torch.searchsorted(starts, flat.contiguous(), right=True) - 1
    order = torch.argsort(which, stable=True)
    counts = torch.bincount(which, minlength=len(triples)).tolist()
    cost = torch.zeros(flat.shape, dtype=dtype, device=device)
    residuals: dict[int, torch.Tensor] = {}  # hypothesis → the frames' scaled residuals in turn [frames·C, H·W]
    done = 0
    for a, count in zip(triples, counts, strict=True):
        if count == 0:
            continue
        chosen, done = order[done : done + count], done + count
        if should_stop is not None and should_stop():
            raise Stopped(f"stopped refining at hypothesis {a} of {n}")
        for k in range(a, a + 3):
            if k not in residuals:
                residuals[k] = torch.cat([r.flatten(2)[0] for r in scorer.scaled_residuals(u[k : k + 1])])
        for k in [k for k in residuals if k < a]:
            del residuals[k]
        # The noise weights along the piece, interpolated linearly in t.
        table = scorer.noise_weights(u[a] + grid * (u[a + 1] - u[a])).to(device, dtype)  # [frames, G]
        step = float(u[a + 1] - u[a])
        for part in chosen.split(OFFSET_CHUNK):
            t = ((flat[part] - float(u[a])) / step).to(dtype)  # [m], in [0, 2]
            basis = lagrange(t)  # [m, 3]
            position = (t * SAMPLES_PER_STEP).clamp(0, len(grid) - 1)
            below = position.floor().long().clamp(max=len(grid) - 2)
            frac = position - below
            source = pixels[part % len(pixels)]
            r = sum(basis[:, i] * residuals[a + i][:, source] for i in range(3))  # [frames·C, m]
            weight = table[:, below] * (1 - frac) + table[:, below + 1] * frac  # [frames, m]
            cost[part] = (weight * (r * r).reshape(len(weight), -1, len(t)).mean(dim=1)).sum(dim=0)
    out = torch.zeros((j, h * w), dtype=dtype, device=device)
    out[:, pixels] = cost.reshape(j, len(pixels))
    return out.reshape(j, 1, h, w)
