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
piecewise.) Each pixel then takes the result of the best fitting window centred within SHIFT_PX of it,
so that near a depth edge its window lies on its own side. Everything streams over the hypotheses:
memory is O(H·W) whatever their number.

Confidence comes from the cost curve: its curvature at the best hypothesis against the cost itself,
and the uniqueness of the minimum (the best cost against the best one at least two hypotheses away).
:func:`cost_volume_depth` fills the least confident pixels from their neighbours and median filters (wider where
the surface is smooth).
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from defocus_common.errors import InputError
from defocus_common.lens import ThinLens
from defocus_common.solve_options import AGGREGATIONS
from depth_server.optics.coc import coc_diameter_px
from depth_server.optics.cross_residual import CrossResidual, noise_energy
from depth_server.optics.psf import RadialPSF, get_psf, psf_kernels

FAR_LIMIT_M = 60.0  # the depth written for "at infinity": beyond it the CoC moves by < F/60 of its range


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

    def describe(self) -> dict[str, object]:
        return {
            "hypotheses": self.hypotheses,
            "step_px": round(self.step_px, 4),
            "bounds_m": [self.bounds_m[0], self.bounds_m[1] if math.isfinite(self.bounds_m[1]) else None],  # None: ∞
            "aggregation": self.aggregation,
            "seconds": round(self.seconds, 3),
        }


MAX_HYPOTHESES = 256
KINK_LIMIT_PX = 8.0  # kinks of kernels up to this CoC are hypotheses; beyond, a kink moves a kernel little


@dataclass(frozen=True)
class Hypotheses:
    """inverse_depth: [K] in 1/m, float64, ascending. breaks: the indices of the hypotheses that start a piece
    (0 and every kink): between two breaks the hypotheses are evenly spaced, at least three to a piece."""

    inverse_depth: torch.Tensor
    breaks: frozenset[int]
    step_px: float = 0.25
    """The CoC step between hypotheses actually taken, px."""

    def __len__(self) -> int:
        return len(self.inverse_depth)


def inverse_depth_hypotheses(
    lenses: Sequence[ThinLens],
    side: str,
    near_m: float | None,
    far_m: float | None,
    step_px: float = 0.25,
    psf: RadialPSF | None = None,
) -> Hypotheses:
    """Inverse depths between the focus distance and infinity on the far side (or the user's bounds), between
    the bounds and the focus distance on the near side.

    Every kink of ``psf`` (:meth:`RadialPSF.kinks_px`, up to KINK_LIMIT_PX) for any of ``lenses`` (every kernel the
    residual uses) is a hypothesis, so that between two breaks each kernel is smooth in 1/d; in between,
    hypotheses are evenly spaced so that no lens's CoC moves by more than ``step_px`` from one to the next, two
    steps at least — ``step_px`` grown by quarters where that would take more than MAX_HYPOTHESES."""
    focus = lenses[0].focus_distance_m
    if side == "far":
        lo_d = focus if near_m is None else max(near_m, focus)
        hi_d = math.inf if far_m is None else far_m
        if hi_d <= lo_d:
            raise InputError(f"the depth range [{near_m}, {far_m}] m holds nothing beyond the focus distance {focus} m")
    else:
        hi_d = focus if far_m is None else min(far_m, focus)
        lo_d = near_m if near_m is not None else focus / 3.0
        if hi_d <= lo_d:
            raise InputError(f"the depth range [{near_m}, {far_m}] m holds nothing before the focus distance {focus} m")
    u_hi, u_lo = 1.0 / lo_d, (0.0 if math.isinf(hi_d) else 1.0 / hi_d)
    edges = {u_lo, u_hi}
    if psf is not None:
        for lens in lenses:
            k = lens.coc_scale_px
            for c in psf.kinks_px(min(max(k * abs(1.0 - focus * u) for u in (u_lo, u_hi)), KINK_LIMIT_PX)):
                u = (1.0 - c / k if side == "far" else 1.0 + c / k) / focus
                if u_lo < u < u_hi:
                    edges.add(u)
    ordered = sorted(edges)
    scale = max(lens.coc_scale_px for lens in lenses) * focus  # |dc/du| = k·F

    def split(step: float) -> list[int]:
        return [max(math.ceil((b - a) * scale / step), 2) for a, b in itertools.pairwise(ordered)]

    steps = split(step_px)
    while sum(steps) + 1 > MAX_HYPOTHESES and 2 * len(steps) + 1 <= MAX_HYPOTHESES:
        step_px *= 1.25  # wide CoCs: coarser between kinks (the interpolation there is exact for the disc)
        steps = split(step_px)
    if sum(steps) + 1 > MAX_HYPOTHESES:
        raise InputError(
            f"the depth range holds {len(steps) - 1} kinks of the PSF, more than {MAX_HYPOTHESES // 2 - 1} hypotheses "
            "can follow: narrow it (dfd_near_m, dfd_far_m) or solve at a lower resolution"
        )
    while sum(steps) < 15:  # at least 16 hypotheses: split the widest steps further
        widest = max(range(len(steps)), key=lambda n: (ordered[n + 1] - ordered[n]) / steps[n])
        steps[widest] += 1
    pieces = [
        torch.linspace(a, b, n + 1, dtype=torch.float64)[:-1]
        for (a, b), n in zip(itertools.pairwise(ordered), steps, strict=True)
    ]
    starts = itertools.accumulate(steps[:-1], initial=0)
    inverse = torch.cat([*pieces, torch.tensor([u_hi], dtype=torch.float64)])
    return Hypotheses(inverse, frozenset(starts), step_px)


class Stopped(Exception):
    """``should_stop`` answered True between two hypotheses: the cost volume was left unfinished."""


def box_filter(x: torch.Tensor, window: int) -> torch.Tensor:
    """Mean over a ``window``×``window`` box (odd) of [B, C, H, W], clipped at the borders (the mean of the
    pixels inside the frame): separable sums over zero-padded windows, over the number of pixels inside."""
    r = window // 2
    h, w = x.shape[-2:]
    sums = F.pad(x, (0, 0, r, r)).unfold(-2, window, 1).sum(dim=-1)
    sums = F.pad(sums, (r, r, 0, 0)).unfold(-1, window, 1).sum(dim=-1)

    def inside(n: int) -> torch.Tensor:
        i = torch.arange(n, device=x.device, dtype=x.dtype)
        return (i + r).clamp(max=n - 1) - (i - r).clamp(min=0) + 1

    return sums / (inside(h)[:, None] * inside(w)[None, :])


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
    threshold = torch.quantile(confidence.flatten().float(), quantile).to(confidence.dtype)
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


def separable_median(x: torch.Tensor, window: int, step: int = 1) -> torch.Tensor:
    """The median over ``window`` pixels (odd) along each column, then along each row, of [B, C, H, W] (borders
    replicated): a robust smoother that keeps steps and, for a window's symmetric samples of a plane, the plane
    (Narendra's separable median; O(window) per pixel, where the square median is O(window²)).

    With ``step`` > 1 it is taken at every ``step``-th pixel of each axis (step² times less work) and interpolated
    bilinearly in between: for a field that is smooth at the window's scale."""
    if step == 1:
        return _median_along_both(x, window, 1)
    h, w = x.shape[-2:]
    rows, cols = -(-(h - 1) // step) * step + 1, -(-(w - 1) // step) * step + 1  # whole steps (padded by replication)
    coarse = _median_along_both(F.pad(x, (0, cols - w, 0, rows - h), mode="replicate"), window, step)
    return F.interpolate(coarse, size=(rows, cols), mode="bilinear", align_corners=True)[..., :h, :w]


def _median_along_both(x: torch.Tensor, window: int, step: int) -> torch.Tensor:
    columns = _median_along_columns(x, window, step)
    return _median_along_columns(columns.transpose(-1, -2), window, step).transpose(-1, -2)


MEDIAN_BAND_ELEMENTS = 1 << 24  # a band's unfolded copy (window × its rows × width): memory stays O(H·W)


def _median_along_columns(x: torch.Tensor, window: int, step: int) -> torch.Tensor:
    """The median over ``window`` rows (replicated at the borders) at every ``step``-th row of [B, C, H, W], in
    bands of rows."""
    padded = F.pad(x, (0, 0, window // 2, window // 2), mode="replicate")
    centres = range(0, x.shape[-2], step)
    per_band = max(1, MEDIAN_BAND_ELEMENTS // (window * x[..., :1, :].numel()))
    bands = []
    for k in range(0, len(centres), per_band):
        n = min(per_band, len(centres) - k)
        rows = padded[..., centres[k] : centres[k] + (n - 1) * step + window, :]
        bands.append(rows.unfold(-2, window, step).median(dim=-1).values)
    return torch.cat(bands, dim=-2)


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


def local_plane(inverse: torch.Tensor, mask: torch.Tensor, window: int, ridge_px2: float = 1e-3) -> torch.Tensor:
    """At every pixel, the least-squares plane a + b·x + c·y through the ``mask``ed values of ``inverse`` in the
    ``window``×``window`` box around it, evaluated there ([1, 1, H, W] float64; NaN where the box holds no masked
    pixel). Inverse depth is affine in the image coordinates on any plane of the scene, so a plane is kept exactly,
    also where the mask cuts the box (a box mean would pull a slope toward the masked pixels' centroid).
    ``ridge_px2`` is added to the coordinates' variances (a full box's are window²/12): a box whose masked pixels
    lie on a line still fits."""
    u, m = inverse.double(), mask.double()
    h, w = u.shape[-2:]
    y, x = torch.meshgrid(
        torch.arange(h, dtype=torch.float64, device=u.device) - h / 2,
        torch.arange(w, dtype=torch.float64, device=u.device) - w / 2,
        indexing="ij",
    )
    x, y = x.expand_as(u), y.expand_as(u)
    moments = box_filter(torch.cat([m, m * x, m * y, m * u, m * x * x, m * y * y, m * x * y, m * x * u, m * y * u], 1),
                         window)  # fmt: skip
    share, sums = moments[:, :1], moments[:, 1:]
    mx, my, mu, xx, yy, xy, xu, yu = (sums / share).unbind(1)
    cxx, cyy, cxy = xx - mx * mx + ridge_px2, yy - my * my + ridge_px2, xy - mx * my
    cxu, cyu = xu - mx * mu, yu - my * mu
    det = cxx * cyy - cxy * cxy
    slope_x, slope_y = (cyy * cxu - cxy * cyu) / det, (cxx * cyu - cxy * cxu) / det
    return (mu + slope_x * (x[:, 0] - mx) + slope_y * (y[:, 0] - my))[:, None]


POLISH_SPAN = 0.12  # the offsets reach ±12 % of the inverse depth: a window whose median sits in a textureless
POLISH_SAMPLES = 25  # patch can be that far off, and a span that stops short leaves the window there


def polish_inverse_depth(
    aif: torch.Tensor,
    images: Sequence[torch.Tensor],
    lenses: Sequence[ThinLens],
    weights: Sequence[float],
    inverse: torch.Tensor,
    smooth: torch.Tensor,
    *,
    aif_lens: ThinLens | None,
    window: int,
    smooth_px: int,
    side: str = "far",
    near_m: float | None = None,
    far_m: float | None = None,
    psf: str = "disc",
    step_px: float = 0.25,
    samples: int = POLISH_SAMPLES,
    should_stop: Callable[[], bool] | None = None,
) -> torch.Tensor:
    """Where the depth is ``smooth`` ([1, 1, H, W] bool, of :func:`cost_volume_depth`), the inverse depth ``inverse``
    ([1, 1, H, W], 1/m) re-estimated from the frames' cost summed over each ``window``: the :func:`local_plane`
    through it, scaled by the factor that fits the frames best over the window (each pixel's cost taken at its own
    depth on the scaled plane, the factors ``samples`` steps within 1 ± POLISH_SPAN), then
    the ``smooth_px`` separable median; elsewhere ``inverse`` as it is.

    Why: each pixel's own minimum gathers on the kinks of the disc's rim (its cost curve has a corner there and noise
    makes the corner the minimum), and a median over such estimates lands on the kink (a plane at 2.5 m, f/22 + f/8:
    +1.8 %). Summed over many pixels, the cost's minimum is at the true depth (the cross residual is exact): the sum
    is what the window takes, without asking the scene to be one plane. Streams over the hypotheses as the volume
    does (the residuals of three hypotheses interpolate any depth of their piece); :class:`Stopped` when
    ``should_stop`` says so."""
    hypotheses, scorer, _ = _prepare(aif, images, lenses, weights, aif_lens, side, near_m, far_m, psf, step_px)
    u = hypotheses.inverse_depth
    share = smooth.to(inverse.dtype)
    area = box_filter(share, window)
    base = torch.where(smooth, local_plane(inverse, smooth, window).to(inverse.dtype), inverse)
    offsets = torch.linspace(-POLISH_SPAN, POLISH_SPAN, samples, dtype=torch.float64)  # relative to the plane
    cost = _offset_costs(scorer, hypotheses, base, smooth, offsets, should_stop)  # [samples, 1, H, W]
    fit = box_filter(cost, window) / area.clamp_min(1e-12)  # the cost is 0 off the smooth region
    h, w = inverse.shape[-2:]
    _, where = _refine_sampled(fit.reshape(samples, h * w), torch.arange(samples, dtype=torch.float64))
    factor = 1.0 + (offsets[0] + where.double() * float(offsets[1] - offsets[0])).reshape(1, 1, h, w)
    moved = (base.double() * factor).clamp(float(u[0]), float(u[-1])).to(inverse.dtype)
    polished = torch.where(smooth, moved, inverse)
    return torch.where(smooth, separable_median(polished, smooth_px, SMOOTH_STEP), inverse)


OFFSET_CHUNK = 1 << 16  # pixels scored at once: the temporaries are [C, offsets, chunk]


def _offset_costs(
    scorer: _Scorer, hypotheses: Hypotheses, base: torch.Tensor, where: torch.Tensor, offsets: torch.Tensor,
    should_stop: Callable[[], bool] | None,
) -> torch.Tensor:  # fmt: skip
    """[len(offsets), 1, H, W]: each pixel's noise-normalised cost (the frames' shares, the channels' mean) at its
    inverse depth ``base`` [1, 1, H, W] × (1 + each offset), from the residuals of the three hypotheses of the piece
    that holds it (computed once each, in order, only where some pixel needs them); only ``where`` ([1, 1, H, W]
    bool) is scored, 0 elsewhere."""
    u = hypotheses.inverse_depth
    n, (h, w), j = len(u), base.shape[-2:], len(offsets)
    dtype, device = base.dtype, base.device
    pixels = where.flatten().nonzero()[:, 0]
    plane = base.flatten()[pixels].double()
    factors = (1.0 + offsets).to(device)
    targets = (plane[None, :] * factors[:, None]).clamp(float(u[0]), float(u[-1]))  # [J, P]
    lowest, highest = targets[0], targets[-1]
    # Triple a (hypotheses a, a+1, a+2 of one piece) scores the segment [u_a, u_a+1) when a starts a piece and
    # [u_a+1, u_a+2) when a+1 does not: the segments it interpolates exactly.
    spans = {}
    for a in range(n - 2):
        if a + 1 in hypotheses.breaks and a not in hypotheses.breaks:
            continue  # a piece's last triple: its segment belongs to the triple before
        lo, hi = float(u[a]) if a in hypotheses.breaks else float(u[a + 1]), float(u[a + 2])
        spans[a] = (-math.inf if a == 0 else lo, math.inf if hi >= float(u[-1]) else hi)
    grid = torch.linspace(0.0, 2.0, 2 * SAMPLES_PER_STEP + 1, dtype=torch.float64)
    cost = torch.zeros((j, len(pixels)), dtype=dtype, device=device)
    residuals: dict[int, list[torch.Tensor]] = {}  # hypothesis → each frame's scaled residual [C, H·W]
    for a, (lo, hi) in spans.items():
        chosen = ((highest >= lo) & (lowest < hi)).nonzero()[:, 0]
        if len(chosen) == 0:
            continue
        if should_stop is not None and should_stop():
            raise Stopped(f"stopped refining at hypothesis {a} of {n}")
        for k in range(a, a + 3):
            if k not in residuals:
                residuals[k] = [r.flatten(2)[0] for r in scorer.scaled_residuals(u[k : k + 1])]
        for k in [k for k in residuals if k < a]:
            del residuals[k]
        # The noise weights along the piece, interpolated linearly in t.
        table = scorer.noise_weights(u[a] + grid * (u[a + 1] - u[a])).to(device, dtype)  # [frames, G]
        step = float(u[a + 1] - u[a])
        for part in chosen.split(OFFSET_CHUNK):
            at = targets[:, part]
            inside = (at >= lo) & (at < hi)
            t = ((at - float(u[a])) / step).to(dtype)  # [J, m], in [0, 2] where inside
            basis = _lagrange(t)  # [J, m, 3]
            position = (t * SAMPLES_PER_STEP).clamp(0, len(grid) - 1)
            below = position.floor().long().clamp(max=len(grid) - 2)
            frac = position - below
            total = torch.zeros_like(t)
            source = pixels[part]
            for f in range(len(scorer.lenses)):
                r = sum(basis[..., i][None] * residuals[a + i][f][:, source][:, None, :] for i in range(3))  # [C, J, m]
                weight = table[f, below] * (1 - frac) + table[f, below + 1] * frac
                total += weight * (r * r).mean(dim=0)
            cost[:, part] += torch.where(inside, total, 0.0)
    out = torch.zeros((j, h * w), dtype=dtype, device=device)
    out[:, pixels] = cost
    return out.reshape(j, 1, h, w)


def _aggregate(cost: torch.Tensor, guide: torch.Tensor | None, window: int, eps: float) -> torch.Tensor:
    """A box mean, or with a guide kornia's (fast, subsampled) guided filter."""
    if guide is None:
        return box_filter(cost, window)
    from kornia.filters import guided_blur

    return guided_blur(guide, cost, window, eps, subsample=2)


# Three evenly spaced hypotheses t = 0, 1, 2 of one piece interpolate the scaled residual, a quadratic in t, by the
# Lagrange basis L_0 = (t − 1)(t − 2)/2, L_1 = −t(t − 2), L_2 = t(t − 1)/2: its aggregated square at t is
# Σ_(i,m) L_i(t)·L_m(t)·G_im, G the aggregated products of the three residuals (six, in the order of _PAIRS).
_PAIRS = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))
SAMPLES_PER_STEP = 8
SHIFT_PX = 1  # each pixel takes the best fitting of the windows centred within this many pixels of it


def _lagrange(t: torch.Tensor) -> torch.Tensor:
    """[*t.shape, 3]: L_0, L_1, L_2 at ``t``."""
    return torch.stack([(t - 1) * (t - 2) / 2, -t * (t - 2), t * (t - 1) / 2], dim=-1)


def _refine_sampled(values: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The minimum of a curve sampled at evenly spaced ``t`` ([S]) per pixel (``values`` [S, H·W]): the lowest
    sample, moved by a parabola through it and its neighbours where both exist; its value and where it is."""
    best, index = values.min(dim=0)
    inner = index.clamp(1, len(t) - 2)
    below, at, above = (values.gather(0, (inner + d)[None])[0] for d in (-1, 0, 1))
    bend = below - 2 * at + above
    usable = (index == inner) & (bend > 0)
    shift = torch.where(usable, 0.5 * (below - above) / bend.where(usable, torch.ones_like(bend)), 0.0).clamp(-1, 1)
    where = t.to(values.device)[index] + shift * float(t[1] - t[0])
    return torch.where(usable, at - 0.25 * (below - above) * shift, best), where


def _best_of_shifted_windows(lowest: torch.Tensor, *fields: torch.Tensor) -> list[torch.Tensor]:
    """Each pixel's ``fields`` taken from the pixel within SHIFT_PX of it whose window fits best (lowest cost):
    near a depth edge, a window wholly on the pixel's own side of it."""
    _, pick = F.max_pool2d(-lowest.float(), 2 * SHIFT_PX + 1, 1, SHIFT_PX, return_indices=True)
    index = pick.flatten()
    return [x.flatten().gather(0, index).reshape(x.shape) for x in (lowest, *fields)]


def _depth_of(inverse: torch.Tensor) -> torch.Tensor:
    return 1.0 / inverse.clamp_min(1.0 / (10 * FAR_LIMIT_M))


def _coc_of(lens: ThinLens | None, inverse: torch.Tensor) -> torch.Tensor:
    """CoC diameters (px) of ``lens`` at the inverse depths ``inverse``; zeros for a pinhole (None)."""
    return coc_diameter_px(_depth_of(inverse), lens) if lens is not None else torch.zeros_like(inverse)


class _Scorer:
    """The noise-normalised cross-residual cost of the blurred frames against the AIF, at any inverse depth."""

    def __init__(
        self, aif: torch.Tensor, images: Sequence[torch.Tensor], lenses: Sequence[ThinLens], weights: Sequence[float],
        aif_lens: ThinLens | None, kernel: RadialPSF, reach: int,
    ) -> None:  # fmt: skip
        self.residual = CrossResidual(aif, images, reach)
        self.lenses, self.aif_lens, self.kernel, self.reach = list(lenses), aif_lens, kernel, reach
        total = float(sum(weights))
        self.shares = [weight / total for weight in weights]

    def noise_weights(self, inverse: torch.Tensor) -> torch.Tensor:
        """[frames, S]: share_j / ((S_b·S_aif)²·(‖h_b‖² + ‖h_aif‖²)) at the inverse depths [S]: the factor that turns
        the square of a frame's scaled residual (below) into its share of the noise-normalised cost."""
        h_aif, s_aif = psf_kernels(self.kernel, _coc_of(self.aif_lens, inverse), self.reach)
        out = []
        for lens, share in zip(self.lenses, self.shares, strict=True):
            h_b, s_b = psf_kernels(self.kernel, _coc_of(lens, inverse), self.reach)
            out.append(share / ((s_b * s_aif) ** 2 * noise_energy(h_b, h_aif)))
        return torch.stack(out)

    def scaled_residuals(self, inverse: torch.Tensor) -> list[torch.Tensor]:
        """Each frame's residual [1, C, H, W] at one inverse depth ([1]) times both kernels' weight sums, S_b·S_aif·r:
        within a piece it is a quadratic in 1/d (exactly so for the disc, whose W and S are linear in c)."""
        h_aif, s_aif = psf_kernels(self.kernel, _coc_of(self.aif_lens, inverse), self.reach)
        aif_spectrum = self.residual.symmetric_spectra(h_aif)[0]
        out = []
        for j, lens in enumerate(self.lenses):
            h_b, s_b = psf_kernels(self.kernel, _coc_of(lens, inverse), self.reach)
            r = self.residual(j, self.residual.symmetric_spectra(h_b)[0], aif_spectrum)
            out.append(r * float(s_b * s_aif))
        return out


def _prepare(
    aif: torch.Tensor, images: Sequence[torch.Tensor], lenses: Sequence[ThinLens], weights: Sequence[float],
    aif_lens: ThinLens | None, side: str, near_m: float | None, far_m: float | None, psf: str, step_px: float,
) -> tuple[Hypotheses, _Scorer, float]:  # fmt: skip
    """The hypotheses, the scorer whose kernels reach every CoC of them, and the largest CoC (px)."""
    kernel = get_psf(psf)
    hypotheses = inverse_depth_hypotheses([*lenses, *([aif_lens] if aif_lens else [])], side, near_m, far_m, step_px,
                                          kernel)  # fmt: skip
    largest_coc = float(max(_coc_of(lens, hypotheses.inverse_depth).max() for lens in [*lenses, aif_lens]))
    reach = math.ceil(kernel.support_px(largest_coc))
    return hypotheses, _Scorer(aif, images, lenses, weights, aif_lens, kernel, reach), largest_coc


def cost_volume(
    aif: torch.Tensor,
    images: Sequence[torch.Tensor],
    lenses: Sequence[ThinLens],
    weights: Sequence[float],
    *,
    aif_lens: ThinLens | None,
    side: str = "far",
    near_m: float | None = None,
    far_m: float | None = None,
    psf: str = "disc",
    aggregation: str = "box",
    window: int = 7,
    guided_eps: float = 1e-4,
    step_px: float = 0.25,
    should_stop: Callable[[], bool] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> CostVolumeResult:
    """Per-pixel depth from the blurred frames and the AIF (all [1, C, H, W], linear, energy-normalised).

    Args:
        lenses: each blurred frame's lens (one focus distance); ``aif_lens`` the AIF's, or None to treat
            the AIF as a pinhole image (the paper's model).
        weights: each blurred frame's share of the cost.
        side: which side of the focus plane the scene lies on (blur alone cannot tell).
        near_m, far_m: depth bounds; None = from the focus distance to infinity (far side).
        aggregation: ``"guided"`` (guided filter, the AIF's luminance as guide) or ``"box"``; ``window`` px.
        should_stop: asked before every hypothesis; True raises :class:`Stopped` (a cancelled job).
        progress: ``progress(done, hypotheses)`` after every hypothesis.
    """
    if aggregation not in AGGREGATIONS:
        raise InputError(f"aggregation must be one of {AGGREGATIONS}, got {aggregation!r}")
    start = time.perf_counter()
    device, dtype = aif.device, aif.dtype
    h, w = aif.shape[-2:]

    # 1. Hypotheses, and every kernel's reach.
    hypotheses, scorer, largest_coc = _prepare(aif, images, lenses, weights, aif_lens, side, near_m, far_m, psf,
                                               step_px)  # fmt: skip
    u = hypotheses.inverse_depth
    n = len(u)
    notes = ()
    if hypotheses.step_px > step_px * (1 + 1e-9):
        notes = (
            f"the cost volume stepped {hypotheses.step_px:.2f} px of CoC between depth hypotheses instead of "
            f"{step_px:g} px: CoCs reach {largest_coc:.0f} px on this depth range and it holds at most "
            f"{MAX_HYPOTHESES} hypotheses, so its depth is coarser; narrow the range (dfd_near_m, dfd_far_m) or "
            "solve at a lower resolution",
        )
    guide = None
    if aggregation == "guided":
        guide = aif.mean(dim=1, keepdim=True)
        guide = guide / guide.amax().clamp_min(1e-12)

    def aggregate(x: torch.Tensor) -> torch.Tensor:
        return _aggregate(x, guide, window, guided_eps)

    noise_weights, scaled_residuals = scorer.noise_weights, lambda k: scorer.scaled_residuals(u[k : k + 1])

    def combined(pairs: list[tuple[torch.Tensor, torch.Tensor]], weights: torch.Tensor) -> torch.Tensor:
        """Σ_j ρ_j·mean_c(a_j·b_j) [1, 1, H, W] over the frames j, ρ_j = frame j's noise weight (``weights`` [F], of
        :func:`noise_weights` where a and b lie) over frame 0's. Every frame's CoC is a fixed multiple of frame 0's,
        so ρ_j barely changes along a piece: the frames are summed before aggregation, and only frame 0's weight is
        followed exactly along the curve."""
        ratios = (weights / weights[0]).tolist()
        return sum(ratio * (a * b).mean(dim=1, keepdim=True) for ratio, (a, b) in zip(ratios, pairs, strict=True))

    # 2. Stream over the hypotheses. Per pixel: the best hypothesis and the costs beside it (for the confidence),
    # and the lowest point of the interpolated cost curve (the depth) and its value.
    best = torch.full((1, 1, h, w), math.inf, device=device, dtype=dtype)
    best_index = torch.zeros((1, 1, h, w), device=device, dtype=torch.long)
    left, right, second = torch.full_like(best, math.inf), torch.full_like(best, math.inf), best.clone()
    lowest, position = torch.full_like(best, math.inf), torch.zeros_like(best)
    recent: list[list[torch.Tensor]] = []  # the scaled residuals of the last two hypotheses, per frame
    squares: list[torch.Tensor] = []  # the aggregated squares of the last three [1, 1, H, W], and the products of
    crossed: list[torch.Tensor] = []  # neighbours one and two hypotheses apart (of the last two)
    previous_cost = previous_weights = None
    for k in range(n):
        if should_stop is not None and should_stop():
            raise Stopped(f"stopped at hypothesis {k} of {n}")
        current = scaled_residuals(k)
        weights_k = noise_weights(u[k : k + 1])[:, 0]
        products = [combined([(r, r) for r in current], weights_k)]
        if recent:
            midway = noise_weights((u[k - 1 : k] + u[k : k + 1]) / 2)[:, 0]
            products.append(combined(list(zip(recent[-1], current, strict=True)), midway))
        if len(recent) == 2:
            products.append(combined(list(zip(recent[-2], current, strict=True)), previous_weights))
        aggregated = aggregate(torch.cat(products, dim=1))
        recent = [*recent[-1:], current]
        squares = [*squares[-2:], aggregated[:, :1]]
        crossed = [*crossed[-1:], aggregated[:, 1:]]
        cost = float(weights_k[0]) * squares[-1]
        previous_weights = weights_k

        if k >= 2 and k - 1 not in hypotheses.breaks:
            # (k−2, k−1, k) lie in one piece: they interpolate its segment [k−1, k], and [k−2, k−1] too when that is
            # the piece's first. t counts hypotheses from k−2; the cost is sampled finely along it.
            first = 0.0 if k - 2 in hypotheses.breaks else 1.0
            t = torch.linspace(first, 2.0, round((2.0 - first) * SAMPLES_PER_STEP) + 1, dtype=torch.float64)
            basis = _lagrange(t)  # [S, 3]
            noise = noise_weights(u[k - 2] + t * (u[k - 1] - u[k - 2]))[0]  # [S]
            gram = torch.cat([*squares, crossed[0][:, :1], crossed[1][:, 1:2], crossed[1][:, :1]], dim=1)  # _PAIRS
            columns = torch.stack([(1.0 if i == m else 2.0) * basis[:, i] * basis[:, m] * noise for i, m in _PAIRS], 1)
            samples = columns.to(device, dtype) @ gram[0].flatten(1)  # [S, H·W]
            value, where = (x.reshape(1, 1, h, w) for x in _refine_sampled(samples, t))
            lower = value < lowest
            lowest = torch.where(lower, value, lowest)
            position = torch.where(lower, (k - 2) + where, position)

        right = torch.where(best_index == k - 1, cost, right)
        far_from_best = (best_index - k).abs() >= 2
        second = torch.where(far_from_best, torch.minimum(second, cost), second)
        better = cost < best
        second = torch.where(better & far_from_best, torch.minimum(second, best), second)
        left = torch.where(better, previous_cost if previous_cost is not None else math.inf, left)
        right = torch.where(better, math.inf, right)
        best_index = torch.where(better, k, best_index)
        best = torch.where(better, cost, best)
        previous_cost = cost
        if progress is not None:
            progress(k + 1, n)

    # 3. Each pixel from its best fitting window nearby; depth and confidence.
    lowest, position, best, left, right, second = _best_of_shifted_windows(lowest, position, best, left, right, second)
    index = position.floor().long().clamp(0, n - 2)
    nodes = u.to(device)
    inverse = (nodes[index] + (position - index) * (nodes[index + 1] - nodes[index])).clamp(float(u[0]), float(u[-1]))
    depth = torch.where(inverse > 1.0 / FAR_LIMIT_M, 1.0 / inverse.clamp_min(1e-300), FAR_LIMIT_M)
    curvature = left - 2.0 * best + right
    finite = torch.isfinite(curvature) & (curvature > 0)
    sharpness = torch.where(finite, curvature / (best + 1e-12), torch.zeros_like(best))
    uniqueness = torch.where(torch.isfinite(second), 1.0 - best / second.clamp_min(1e-20), torch.ones_like(best))
    confidence = (sharpness / (1.0 + sharpness)) * uniqueness.clamp(0.0, 1.0)
    bounds = sorted((float(_depth_of(u[0])), float(_depth_of(u[-1]))))
    return CostVolumeResult(
        depth_m=depth.to(dtype),
        inverse_depth=inverse.to(dtype),
        confidence=confidence.to(dtype),
        hypotheses=n,
        bounds_m=(bounds[0], bounds[1] if float(u[0]) > 0 else math.inf),
        seconds=time.perf_counter() - start,
        aggregation=aggregation,
        step_px=hypotheses.step_px,
        notes=notes,
    )
