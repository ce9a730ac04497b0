"""Depth from defocus without a learned prior: a cost volume over inverse-depth hypotheses.

For each hypothesis u = 1/d (uniform in u: the CoC is linear in 1/d), every blurred frame is
predicted from the AIF by one shift-invariant blur (the relative PSF when the AIF's own defocus is
modelled, :mod:`depth_server.optics.relative`), computed by FFT with zero padding — exactly the scatter
model for a constant depth, borders included. The matching cost is the weighted squared residual,
aggregated over a box (or edge-aware, by a guided filter whose guide is the AIF). The minimum is
streamed over the hypotheses, so memory is O(H·W) whatever their number, and refined to sub-hypothesis
precision by a parabola through the best cost and its neighbours.

Confidence comes from the cost curve: its curvature at the minimum against the cost itself, and the
uniqueness of the minimum (the best cost against the best one at least two hypotheses away).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from defocus_common.errors import InputError
from defocus_common.lens import ThinLens
from depth_server.optics.coc import coc_diameter_px
from depth_server.optics.psf import get_psf
from depth_server.optics.relative import RelativeBlur, psf_kernel

AGGREGATIONS = ("guided", "box")
FAR_LIMIT_M = 60.0  # the depth written for "at infinity": beyond it the CoC moves by < F/60 of its range


@dataclass(frozen=True)
class CostVolumeResult:
    """depth_m, confidence: [1, 1, H, W]; inverse_depth in 1/m; bounds_m the hypotheses' depth range."""

    depth_m: torch.Tensor
    inverse_depth: torch.Tensor
    confidence: torch.Tensor
    hypotheses: int
    bounds_m: tuple[float, float]
    seconds: float
    aggregation: str = "box"

    def describe(self) -> dict[str, object]:
        return {
            "hypotheses": self.hypotheses,
            "bounds_m": [self.bounds_m[0], self.bounds_m[1] if math.isfinite(self.bounds_m[1]) else "inf"],
            "aggregation": self.aggregation,
            "seconds": round(self.seconds, 3),
        }


def inverse_depth_hypotheses(
    lenses: Sequence[ThinLens], side: str, near_m: float | None, far_m: float | None, step_px: float = 0.25
) -> torch.Tensor:
    """Inverse depths (1/m, float64, descending depth order irrelevant) spaced so that the widest-aperture
    frame's CoC moves by at most ``step_px`` between neighbours; between the focus distance and infinity on
    the far side (or the user's bounds), between the bounds and the focus distance on the near side."""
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
    scale = max(lens.coc_scale_px for lens in lenses) * focus  # |dc/du| = k·F
    count = int(min(max(math.ceil((u_hi - u_lo) * scale / step_px) + 1, 16), 256))
    return torch.linspace(u_lo, u_hi, count, dtype=torch.float64)


def _fast_size(n: int) -> int:
    """The smallest m ≥ n whose prime factors are 2, 3 and 5 (fast FFT sizes)."""
    m = n
    while True:
        k = m
        for p in (2, 3, 5):
            while k % p == 0:
                k //= p
        if k == 1:
            return m
        m += 1


def _kernel_spectrum(coc_px: float, psf, shape: tuple[int, int], reach: int, device, dtype) -> torch.Tensor:
    """rfft2 of the normalised PSF of diameter ``coc_px`` centred at (0, 0) of an array of ``shape``."""
    full = torch.zeros(shape, dtype=torch.float64)
    full[: 2 * reach + 1, : 2 * reach + 1] = psf_kernel(psf, torch.tensor(coc_px), reach)
    return torch.fft.rfft2(torch.roll(full, (-reach, -reach), (0, 1)).to(device, dtype))


def box_filter(x: torch.Tensor, window: int) -> torch.Tensor:
    """Mean over a ``window``×``window`` box (odd) of [B, C, H, W], clipped at the borders (the mean of the
    pixels inside the frame); O(1) per pixel through an integral image, in float64."""
    r = window // 2
    h, w = x.shape[-2:]

    def integral(t: torch.Tensor) -> torch.Tensor:
        return F.pad(t.cumsum(-2).cumsum(-1), (1, 0, 1, 0))

    rows = torch.arange(h, device=x.device)
    cols = torch.arange(w, device=x.device)
    y0, y1 = (rows - r).clamp(0, h), (rows + r + 1).clamp(0, h)
    x0, x1 = (cols - r).clamp(0, w), (cols + r + 1).clamp(0, w)
    s = integral(x.to(torch.float64))
    total = s[..., y1, :][..., x1] - s[..., y0, :][..., x1] - s[..., y1, :][..., x0] + s[..., y0, :][..., x0]
    count = (y1 - y0)[:, None] * (x1 - x0)[None, :]
    return (total / count).to(x.dtype)


FILL_QUANTILE = 0.1
MEDIAN_PX = 9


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


def cost_volume_depth(estimate: CostVolumeResult, median_px: int = MEDIAN_PX) -> torch.Tensor:
    """The estimator's inverse depth (1/m, [1, 1, H, W]): unconfident pixels filled from their neighbours,
    then a ``median_px`` median filter (kornia's), which removes isolated wrong minima and keeps edges."""
    from kornia.filters import median_blur

    filled = fill_unconfident(estimate.inverse_depth, estimate.confidence)
    return median_blur(filled, median_px) if median_px > 1 else filled


def _aggregate(cost: torch.Tensor, guide: torch.Tensor | None, window: int, eps: float) -> torch.Tensor:
    """A box mean, or with a guide kornia's (fast, subsampled) guided filter."""
    if guide is None:
        return box_filter(cost, window)
    from kornia.filters import guided_blur

    return guided_blur(guide, cost, window, eps, subsample=2)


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
) -> CostVolumeResult:
    """Per-pixel depth from the blurred frames and the AIF (all [1, C, H, W], linear, energy-normalised).

    Args:
        lenses: each blurred frame's lens (one focus distance); ``aif_lens`` the AIF's, or None to treat
            the AIF as a pinhole image (the paper's model).
        side: which side of the focus plane the scene lies on (blur alone cannot tell).
        near_m, far_m: depth bounds; None = from the focus distance to infinity (far side).
        aggregation: ``"guided"`` (guided filter, the AIF's luminance as guide) or ``"box"``; ``window`` px.
    """
    if aggregation not in AGGREGATIONS:
        raise InputError(f"aggregation must be one of {AGGREGATIONS}, got {aggregation!r}")
    start = time.perf_counter()
    kernel = get_psf(psf)
    device, dtype = aif.device, aif.dtype
    u = inverse_depth_hypotheses(lenses, side, near_m, far_m, step_px)
    depths = torch.where(u > 0, 1.0 / u.clamp_min(1e-300), torch.full_like(u, math.inf))
    cocs = []
    for lens in lenses:
        c_b = coc_diameter_px(depths.clamp_max(FAR_LIMIT_M * 10), lens)
        if aif_lens is not None:
            c_b = RelativeBlur(kernel, lens.f_number / aif_lens.f_number, float(c_b.max())).relative_coc(c_b)
        cocs.append(c_b)
    reach = math.ceil(kernel.support_px(float(max(c.max() for c in cocs))))
    h, w = aif.shape[-2:]
    shape = (_fast_size(h + 2 * reach), _fast_size(w + 2 * reach))  # ≥ the linear convolution's extent
    spectrum = torch.fft.rfft2(F.pad(aif, (reach, shape[1] - w - reach, reach, shape[0] - h - reach)))
    guide = None
    if aggregation == "guided":
        guide = aif.mean(dim=1, keepdim=True)
        guide = guide / guide.amax().clamp_min(1e-12)
    total_weight = float(sum(weights))

    best = torch.full((1, 1, h, w), math.inf, device=device, dtype=dtype)
    best_index = torch.zeros((1, 1, h, w), device=device, dtype=torch.long)
    left, right, second = torch.full_like(best, math.inf), torch.full_like(best, math.inf), best.clone()
    previous = None
    for k in range(len(u)):
        cost = torch.zeros((1, 1, h, w), device=device, dtype=dtype)
        for image, c, weight in zip(images, cocs, weights, strict=True):
            predicted = torch.fft.irfft2(spectrum * _kernel_spectrum(float(c[k]), kernel, shape, reach, device, dtype),
                                         s=shape)[..., reach : reach + h, reach : reach + w]  # fmt: skip
            cost += (weight / total_weight) * ((predicted - image) ** 2).mean(dim=1, keepdim=True)
        cost = _aggregate(cost, guide, window, guided_eps)
        right = torch.where(best_index == k - 1, cost, right)
        far_from_best = (best_index - k).abs() >= 2
        second = torch.where(far_from_best, torch.minimum(second, cost), second)
        better = cost < best
        moved_far = better & far_from_best
        second = torch.where(moved_far, torch.minimum(second, best), second)
        left = torch.where(better, previous if previous is not None else torch.full_like(cost, math.inf), left)
        right = torch.where(better, torch.full_like(cost, math.inf), right)
        best_index = torch.where(better, torch.full_like(best_index, k), best_index)
        best = torch.where(better, cost, best)
        previous = cost

    # Sub-hypothesis minimum: a parabola through (k−1, k, k+1) where both neighbours exist.
    curvature = left - 2.0 * best + right
    finite = torch.isfinite(curvature) & (curvature > 0)
    offset = torch.where(finite, 0.5 * (left - right) / curvature.where(finite, torch.ones_like(curvature)), 0.0)
    position = best_index.to(torch.float64) + offset.clamp(-0.5, 0.5).to(torch.float64)
    step = (u[1] - u[0]).to(device)
    inverse = (u[0].to(device) + position * step).clamp(min=float(u[0]), max=float(u[-1]))
    depth = torch.where(inverse > 1.0 / FAR_LIMIT_M, 1.0 / inverse.clamp_min(1e-300), FAR_LIMIT_M)

    sharpness = torch.where(finite, curvature / (best + 1e-12), torch.zeros_like(best))
    uniqueness = torch.where(torch.isfinite(second), 1.0 - best / second.clamp_min(1e-20), torch.ones_like(best))
    confidence = (sharpness / (1.0 + sharpness)) * uniqueness.clamp(0.0, 1.0)
    bounds = sorted((float(depths[0]), float(depths[-1])))
    return CostVolumeResult(
        depth_m=depth.to(dtype),
        inverse_depth=inverse.to(dtype),
        confidence=confidence.to(dtype),
        hypotheses=len(u),
        bounds_m=(bounds[0], bounds[1]),
        seconds=time.perf_counter() - start,
        aggregation=aggregation,
    )
