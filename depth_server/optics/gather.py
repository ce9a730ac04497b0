"""The defocus scatter model computed as a gather, in plain PyTorch, with a recomputing backward.

x_b(i) = Σ_u x(u) · W(|i − u|; c(u)) / Z(c(u)),   Z(c) = Σ_o W(|o|; c),   c(u) = min(c(d(u)), cap)

Each output pixel sums its neighbours weighted by the neighbour's own PSF, so no atomics or scatter
are needed. Offsets are grouped by distance: every offset at one distance shares one weight map, so a
group costs one multiply and then one shifted add per offset. Memory is O(B·C·H·W) whatever the
window: nothing of size K² is ever held, the CoC is folded into the operator, and the backward
recomputes the weights instead of storing them. Light that a source spreads beyond the frame is lost
and nothing enters from outside it (zero-flux borders): the frame is a crop of a larger scene.
"""

from __future__ import annotations

import math
from functools import lru_cache

import torch

from defocus_common.lens import ThinLens
from depth_server.optics.coc import coc_ddepth_px_per_m, coc_diameter_px
from depth_server.optics.psf import RadialPSF

OffsetGroup = tuple[float, tuple[tuple[int, int], ...]]


@lru_cache(maxsize=64)
def _all_offset_groups(half_px: int) -> tuple[tuple[int, tuple[tuple[int, int], ...]], ...]:
    groups: dict[int, list[tuple[int, int]]] = {}
    for dy in range(-half_px, half_px + 1):
        for dx in range(-half_px, half_px + 1):
            groups.setdefault(dy * dy + dx * dx, []).append((dy, dx))
    return tuple((sq, tuple(offsets)) for sq, offsets in sorted(groups.items()))


def offset_groups(half_px: int, support_px: float) -> tuple[OffsetGroup, ...]:
    """Offsets (dy, dx) with |dy|, |dx| ≤ ``half_px`` and distance < ``support_px``, grouped by distance."""
    limit = support_px * support_px
    return tuple((math.sqrt(sq), offsets) for sq, offsets in _all_offset_groups(half_px) if sq < limit)


BAND_BYTES = 4 << 20
"""The forward render goes by bands of output rows of about this many bytes of the image, each band from its own
source rows and the window's reach around them: over a whole 2808×1872 frame every shifted add streamed it from
memory (221 offsets of f/4 at 15.8 px: 2.0–2.7 s whole, 0.83 s by bands of 128 rows, 1.04 s by 256), for the same
values bit for bit; a frame that fits the CPU's cache gains nothing by bands (640×480: 43 ms against 32 ms), so it
is one band."""


def _shifted_add(dst: torch.Tensor, src: torch.Tensor, dy: int, dx: int, dst_top: int = 0, src_top: int = 0) -> None:
    """dst[..., y + dy, x + dx] += src[..., y, x] wherever both are inside the frame: ``dst`` and ``src`` hold the
    frame's rows from ``dst_top`` and ``src_top`` on (bands of it; by default both the whole frame)."""
    w = dst.shape[-1]
    lo = max(dst_top, src_top + dy)
    hi = min(dst_top + dst.shape[-2], src_top + src.shape[-2] + dy)
    if lo >= hi or abs(dx) >= w:
        return
    dst[..., lo - dst_top : hi - dst_top, max(dx, 0) : w + min(dx, 0)] += src[
        ..., lo - dy - src_top : hi - dy - src_top, max(-dx, 0) : w - max(dx, 0)
    ]


def psf_normaliser(
    coc_px: torch.Tensor, psf: RadialPSF, groups: tuple[OffsetGroup, ...], *, dcoc: bool = False
) -> torch.Tensor:
    """Z(c) = Σ_o W(|o|; c) over the integer offsets of ``groups`` (∂Z/∂c with ``dcoc``); shape of ``coc_px``."""
    weight = psf.weight_dcoc if dcoc else psf.weight
    norm = torch.zeros_like(coc_px)
    for dist, offsets in groups:
        norm.add_(weight(dist, coc_px), alpha=len(offsets))
    return norm


def _channel_dot(a: torch.Tensor, b: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    """out[:, 0] = Σ_ch a[:, ch] · b[:, ch], without a [B, C, H, W] temporary."""
    out.zero_()
    for ch in range(a.shape[1]):
        out.addcmul_(a[:, ch : ch + 1], b[:, ch : ch + 1])
    return out


class _Defocus(torch.autograd.Function):
    @staticmethod
    def forward(ctx, image, depth_m, lens, coc_cap_px, psf, groups):  # type: ignore[override]
        coc = coc_diameter_px(depth_m, lens).clamp_(max=coc_cap_px)
        norm = psf_normaliser(coc, psf, groups)
        out = torch.zeros_like(image)
        h = image.shape[-2]
        rows = max(1, BAND_BYTES // (image[..., :1, :].numel() * image.element_size()))
        reach = max([0, *(abs(dy) for _, offsets in groups for dy, _ in offsets)])  # rows an offset reaches
        for top in range(0, h, rows):  # each output band from the source rows its offsets reach
            bottom = min(h, top + rows)
            lo, hi = max(0, top - reach), min(h, bottom + reach)
            band = out[..., top:bottom, :]
            source, band_coc, band_norm = image[..., lo:hi, :], coc[..., lo:hi, :], norm[..., lo:hi, :]
            for dist, offsets in groups:
                spread = source * psf.weight(dist, band_coc).div_(band_norm)
                for dy, dx in offsets:
                    _shifted_add(band, spread, dy, dx, top, lo)
        ctx.save_for_backward(image, depth_m, norm)
        ctx.lens, ctx.coc_cap_px, ctx.psf, ctx.groups = lens, coc_cap_px, psf, groups
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):  # type: ignore[override]
        image, depth_m, norm = ctx.saved_tensors
        psf, groups = ctx.psf, ctx.groups
        need_depth = ctx.needs_input_grad[1]
        grad_out = grad_out.contiguous()
        coc = coc_diameter_px(depth_m, ctx.lens).clamp_(max=ctx.coc_cap_px)
        # G(u) = Σ_o g(u + o) W_o(c(u));  A(u) = Σ_ch x_ch(u) Σ_o g_ch(u + o) ∂W_o/∂c(c(u)).
        gathered = torch.zeros_like(image)
        ring = torch.empty_like(image)
        if need_depth:
            dot, acc_dc = torch.empty_like(coc), torch.zeros_like(coc)
        for dist, offsets in groups:
            ring.zero_()
            for dy, dx in offsets:
                _shifted_add(ring, grad_out, -dy, -dx)
            gathered.addcmul_(ring, psf.weight(dist, coc))
            if need_depth:
                acc_dc.addcmul_(_channel_dot(image, ring, dot), psf.weight_dcoc(dist, coc))
        del ring
        grad_depth = None
        if need_depth:
            # ∂L/∂c = Σ_ch x_ch/Z · (G'_ch − Z'/Z · G_ch) = (A − Z'/Z · Σ_ch x_ch G_ch) / Z, then chain to depth.
            # Z' = ∂Z/∂c is summed only now, after the ring buffer is freed, to keep the peak low.
            norm_dc = psf_normaliser(coc, psf, groups, dcoc=True)
            grad_coc = acc_dc.addcmul_(_channel_dot(image, gathered, dot), norm_dc.div_(norm), value=-1.0).div_(norm)
            unclamped = coc_diameter_px(depth_m, ctx.lens) <= ctx.coc_cap_px
            grad_depth = grad_coc.mul_(coc_ddepth_px_per_m(depth_m, ctx.lens)).mul_(unclamped)
        grad_image = gathered.div_(norm) if ctx.needs_input_grad[0] else None
        return grad_image, grad_depth, None, None, None, None


def defocus(
    image: torch.Tensor,
    depth_m: torch.Tensor,
    lens: ThinLens,
    coc_cap_px: float,
    psf: RadialPSF,
    groups: tuple[OffsetGroup, ...],
) -> torch.Tensor:
    """Differentiable spatially varying defocus of ``image`` [B, C, H, W] at ``depth_m`` [B, 1, H, W].

    CoCs are clamped to ``coc_cap_px``; ``groups`` (from :func:`offset_groups`) must cover every
    offset where the PSF of the largest clamped CoC is non-zero. Inputs are not validated here:
    :func:`depth_server.optics.render.render_defocus` does that and plans the window.
    """
    return _Defocus.apply(image, depth_m, lens, coc_cap_px, psf, groups)
