"""Fused Triton kernels for the defocus gather: forward, and backward for both the image and the depth.

Same model as :mod:`depth_server.optics.gather` (scatter computed as a gather, zero-flux borders),
three kernels, no atomics:

- normaliser: 1/Z(c) per source pixel, Z = Σ_o W(|o|; c), summed over one quadrant with
  multiplicities; run once per forward call.
- forward: each output pixel gathers x(u)·W(|i − u|; c(u))/Z(u) from its neighbours.
- backward: each source pixel u gathers g(u + o) with its own PSF, which gives ∂L/∂x(u) and,
  with Z and ∂Z/∂c summed in the same loop, ∂L/∂c(u) and ∂L/∂d(u). No buffer is saved from the
  forward pass besides the inputs.

The CoC is computed inside the kernels from the depth (c = min(k·|d − F|/d, cap)). Each tile of
TH×TW pixels loops only over the radius its neighbourhood needs: the backward and the normaliser
over the largest PSF among the tile's own pixels, the forward over the largest among the tiles whose
sources can reach it. Accumulation is float32 (float64 for float64 inputs); inputs may be float32,
float16 or bfloat16. CUDA tensors run compiled; CPU tensors run under Triton's interpreter, only when
TRITON_INTERPRET=1 was set before this module was imported (for tests).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from defocus_common.lens import ThinLens
from depth_server.optics.coc import coc_diameter_px
from depth_server.optics.psf import DiscPSF, GaussianPSF, RadialPSF

try:
    import triton
    import triton.language as tl
    from triton import knobs
except ImportError:  # the PyTorch path still works without triton
    triton = None

TRITON_AVAILABLE = triton is not None
INTERPRETED = TRITON_AVAILABLE and bool(knobs.runtime.interpret)
TILE = (8, 32)  # (TH, TW): 256 pixels a program


def psf_code(psf: RadialPSF) -> int | None:
    """0 for the disc, 1 for the Gaussian, None for a PSF the kernels do not implement."""
    if isinstance(psf, DiscPSF):
        return 0
    if isinstance(psf, GaussianPSF):
        return 1
    return None


def unavailable_reason(device: torch.device, psf: RadialPSF) -> str | None:
    """Why the Triton path cannot run for tensors on ``device`` with ``psf``, or None if it can."""
    if not TRITON_AVAILABLE:
        return "triton is not installed (pip install triton)"
    if psf_code(psf) is None:
        return f"the Triton kernels implement the disc and Gaussian PSFs, not {type(psf).__name__}"
    if device.type == "cuda":
        return None if not INTERPRETED else "TRITON_INTERPRET=1 is set: the kernels run only on CPU tensors"
    if device.type == "cpu":
        if INTERPRETED:
            return None
        return "backend='triton' on CPU tensors needs TRITON_INTERPRET=1 set before depth_server is imported"
    return f"the Triton kernels run on CUDA (or, interpreted, CPU) tensors, not {device.type}"


if TRITON_AVAILABLE:

    @triton.jit
    def _coc(d, k, focus, cap):
        return tl.minimum(k * tl.abs(d - focus) / d, cap)

    @triton.jit
    def _weight(m, c, PSF: tl.constexpr, sigma0):
        if PSF == 0:
            w = tl.minimum(tl.maximum((c + 1.0) * 0.5 - m, 0.0), 1.0)
        else:
            s2 = 0.0625 * c * c + sigma0 * sigma0
            w = tl.where(m * m < 9.0 * s2, tl.exp(-(m * m) / (2.0 * s2)), 0.0)
        return w

    @triton.jit
    def _weight_dc(m, c, PSF: tl.constexpr, sigma0):
        if PSF == 0:
            rim = (c + 1.0) * 0.5 - m
            wd = tl.where((rim > 0.0) & (rim < 1.0), 0.5, 0.0)
        else:
            s2 = 0.0625 * c * c + sigma0 * sigma0
            w = tl.where(m * m < 9.0 * s2, tl.exp(-(m * m) / (2.0 * s2)), 0.0)
            wd = w * (m * m) * c / (16.0 * s2 * s2)
        return wd

    @triton.jit
    def _normaliser_kernel(
        depth_ptr,
        inv_norm_ptr,
        radius_ptr,
        H,
        W,
        tiles_x,
        n_tiles,
        k,
        focus,
        cap,
        sigma0,
        PSF: tl.constexpr,
        TH: tl.constexpr,
        TW: tl.constexpr,
    ):
        t = tl.program_id(0)
        b = tl.program_id(1)
        idx = tl.arange(0, TH * TW)
        py = (t // tiles_x) * TH + idx // TW
        px = (t % tiles_x) * TW + idx % TW
        inside = (py < H) & (px < W)
        pix = b * H * W + py * W + px
        c = _coc(tl.load(depth_ptr + pix, mask=inside, other=1.0).to(inv_norm_ptr.dtype.element_ty), k, focus, cap)
        zero = tl.zeros((TH * TW,), dtype=inv_norm_ptr.dtype.element_ty)
        radius = tl.load(radius_ptr + b * n_tiles + t)
        norm = zero
        for dy in range(0, radius + 1):
            my = tl.where(zero + dy == 0, 1.0, 2.0)
            for dx in range(0, radius + 1):
                mult = my * tl.where(zero + dx == 0, 1.0, 2.0)
                norm += mult * _weight(tl.sqrt(zero + (dy * dy + dx * dx)), c, PSF, sigma0)
        tl.store(inv_norm_ptr + pix, 1.0 / norm, mask=inside)

    @triton.jit
    def _forward_kernel(
        image_ptr,
        depth_ptr,
        inv_norm_ptr,
        out_ptr,
        radius_ptr,
        C,
        H,
        W,
        tiles_x,
        n_tiles,
        k,
        focus,
        cap,
        sigma0,
        PSF: tl.constexpr,
        BLOCK_C: tl.constexpr,
        TH: tl.constexpr,
        TW: tl.constexpr,
    ):
        t = tl.program_id(0)
        b = tl.program_id(1)
        acc_t = inv_norm_ptr.dtype.element_ty
        idx = tl.arange(0, TH * TW)
        py = (t // tiles_x) * TH + idx // TW
        px = (t % tiles_x) * TW + idx % TW
        inside = (py < H) & (px < W)
        ch = tl.arange(0, BLOCK_C)
        ch_ok = ch < C
        plane = (b * C + ch) * H * W
        zero = tl.zeros((TH * TW,), dtype=acc_t)
        acc = tl.zeros((BLOCK_C, TH * TW), dtype=acc_t)
        radius = tl.load(radius_ptr + b * n_tiles + t)
        for dy in range(-radius, radius + 1):
            sy = py - dy
            for dx in range(-radius, radius + 1):
                sx = px - dx
                ok = inside & (sy >= 0) & (sy < H) & (sx >= 0) & (sx < W)
                src = sy * W + sx
                d = tl.load(depth_ptr + b * H * W + src, mask=ok, other=1.0).to(acc_t)
                inv = tl.load(inv_norm_ptr + b * H * W + src, mask=ok, other=0.0)
                w = _weight(tl.sqrt(zero + (dy * dy + dx * dx)), _coc(d, k, focus, cap), PSF, sigma0) * inv
                x = tl.load(image_ptr + plane[:, None] + src[None, :], mask=ch_ok[:, None] & ok[None, :], other=0.0)
                acc += x.to(acc_t) * w[None, :]
        out = plane[:, None] + (py * W + px)[None, :]
        tl.store(out_ptr + out, acc.to(out_ptr.dtype.element_ty), mask=ch_ok[:, None] & inside[None, :])

    @triton.jit
    def _backward_kernel(
        image_ptr,
        depth_ptr,
        grad_out_ptr,
        grad_image_ptr,
        grad_depth_ptr,
        radius_ptr,
        C,
        H,
        W,
        tiles_x,
        n_tiles,
        k,
        focus,
        cap,
        sigma0,
        PSF: tl.constexpr,
        NEED_IMAGE: tl.constexpr,
        NEED_DEPTH: tl.constexpr,
        ACC: tl.constexpr,
        BLOCK_C: tl.constexpr,
        TH: tl.constexpr,
        TW: tl.constexpr,
    ):
        t = tl.program_id(0)
        b = tl.program_id(1)
        acc_t = ACC
        idx = tl.arange(0, TH * TW)
        py = (t // tiles_x) * TH + idx // TW
        px = (t % tiles_x) * TW + idx % TW
        inside = (py < H) & (px < W)
        own = py * W + px
        ch = tl.arange(0, BLOCK_C)
        ch_ok = ch < C
        plane = (b * C + ch) * H * W
        own_mask = ch_ok[:, None] & inside[None, :]
        d = tl.load(depth_ptr + b * H * W + own, mask=inside, other=1.0).to(acc_t)
        c = _coc(d, k, focus, cap)
        x = tl.load(image_ptr + plane[:, None] + own[None, :], mask=own_mask, other=0.0).to(acc_t)
        zero = tl.zeros((TH * TW,), dtype=acc_t)
        norm = zero
        norm_dc = zero
        dot_w = zero  # Σ_o W_o Σ_ch x_ch g_ch(u + o)
        dot_dc = zero  # Σ_o ∂W_o/∂c Σ_ch x_ch g_ch(u + o)
        gathered = tl.zeros((BLOCK_C, TH * TW), dtype=acc_t)
        radius = tl.load(radius_ptr + b * n_tiles + t)
        for dy in range(-radius, radius + 1):
            ty = py + dy
            for dx in range(-radius, radius + 1):
                tx = px + dx
                m = tl.sqrt(zero + (dy * dy + dx * dx))
                w = _weight(m, c, PSF, sigma0)
                wd = _weight_dc(m, c, PSF, sigma0)
                norm += w
                norm_dc += wd
                ok = inside & (ty >= 0) & (ty < H) & (tx >= 0) & (tx < W)
                g = tl.load(
                    grad_out_ptr + plane[:, None] + (ty * W + tx)[None, :], mask=ch_ok[:, None] & ok[None, :], other=0.0
                ).to(acc_t)
                gathered += g * w[None, :]
                xg = tl.sum(x * g, axis=0)
                dot_w += w * xg
                dot_dc += wd * xg
        inv = 1.0 / norm
        if NEED_IMAGE:
            tl.store(
                grad_image_ptr + plane[:, None] + own[None, :],
                (gathered * inv[None, :]).to(grad_image_ptr.dtype.element_ty),
                mask=own_mask,
            )
        if NEED_DEPTH:
            grad_c = (dot_dc - norm_dc * inv * dot_w) * inv
            raw = k * tl.abs(d - focus) / d
            sign = tl.where(d > focus, 1.0, tl.where(d < focus, -1.0, 0.0))
            dc_dd = tl.where(raw <= cap, k * focus * sign / (d * d), 0.0)
            tl.store(
                grad_depth_ptr + b * H * W + own, (grad_c * dc_dd).to(grad_depth_ptr.dtype.element_ty), mask=inside
            )


def tile_radii(
    coc_px: torch.Tensor, psf: RadialPSF, half_px: int, tile: tuple[int, int] = TILE
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-tile loop radii [B, tiles] (int32): (own, reach).

    ``own`` holds the largest PSF among a tile's pixels (backward, normaliser); ``reach`` the largest
    among the tiles whose sources can land in it, i.e. within ``half_px`` (forward).
    """
    th, tw = tile
    cmax = F.max_pool2d(coc_px, (th, tw), stride=(th, tw), ceil_mode=True)
    ay, ax = math.ceil(half_px / th), math.ceil(half_px / tw)
    reach = F.max_pool2d(cmax, (2 * ay + 1, 2 * ax + 1), stride=1, padding=(ay, ax)) if half_px else cmax

    def radius(c: torch.Tensor) -> torch.Tensor:
        r = torch.ceil(psf.support_px(c)) - 1
        return r.clamp(0, half_px).to(torch.int32).flatten(1).contiguous()

    return radius(cmax), radius(reach)


def _acc_dtype(image: torch.Tensor):
    return tl.float64 if image.dtype == torch.float64 else tl.float32


def _launch_shape(image: torch.Tensor, tile: tuple[int, int]) -> tuple[int, int, int]:
    _, _, h, w = image.shape
    tiles_x = triton.cdiv(w, tile[1])
    return tiles_x, triton.cdiv(h, tile[0]) * tiles_x, triton.next_power_of_2(image.shape[1])


class _TritonDefocus(torch.autograd.Function):
    @staticmethod
    def forward(ctx, image, depth_m, lens, coc_cap_px, psf, half_px, tile):  # type: ignore[override]
        image, depth_m = image.contiguous(), depth_m.contiguous()
        acc = torch.float64 if image.dtype == torch.float64 else torch.float32
        b, c, h, w = image.shape
        with torch.no_grad():
            coc = coc_diameter_px(depth_m.to(acc), lens).clamp_(max=coc_cap_px)
        own, reach = tile_radii(coc, psf, half_px, tile)
        del coc
        tiles_x, n_tiles, block_c = _launch_shape(image, tile)
        scalars = (lens.coc_scale_px, lens.focus_distance_m, coc_cap_px, getattr(psf, "sigma_floor_px", 0.25))
        inv_norm = torch.empty((b, 1, h, w), dtype=acc, device=image.device)
        grid = (n_tiles, b)
        _normaliser_kernel[grid](
            depth_m, inv_norm, own, h, w, tiles_x, n_tiles, *scalars, PSF=psf_code(psf), TH=tile[0], TW=tile[1]
        )
        out = torch.empty_like(image)
        _forward_kernel[grid](
            image,
            depth_m,
            inv_norm,
            out,
            reach,
            c,
            h,
            w,
            tiles_x,
            n_tiles,
            *scalars,
            PSF=psf_code(psf),
            BLOCK_C=block_c,
            TH=tile[0],
            TW=tile[1],
        )
        ctx.save_for_backward(image, depth_m, own)
        ctx.args = (lens, coc_cap_px, psf, tile, scalars)
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):  # type: ignore[override]
        image, depth_m, own = ctx.saved_tensors
        _, _, psf, tile, scalars = ctx.args
        need_image, need_depth = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        b, c, h, w = image.shape
        tiles_x, n_tiles, block_c = _launch_shape(image, tile)
        grad_image = torch.empty_like(image) if need_image else image  # a placeholder pointer when unused
        grad_depth = torch.empty_like(depth_m) if need_depth else depth_m
        _backward_kernel[(n_tiles, b)](
            image,
            depth_m,
            grad_out.contiguous(),
            grad_image,
            grad_depth,
            own,
            c,
            h,
            w,
            tiles_x,
            n_tiles,
            *scalars,
            PSF=psf_code(psf),
            NEED_IMAGE=need_image,
            NEED_DEPTH=need_depth,
            ACC=_acc_dtype(image),
            BLOCK_C=block_c,
            TH=tile[0],
            TW=tile[1],
        )
        return (grad_image if need_image else None), (grad_depth if need_depth else None), None, None, None, None, None


def defocus_triton(
    image: torch.Tensor,
    depth_m: torch.Tensor,
    lens: ThinLens,
    coc_cap_px: float,
    psf: RadialPSF,
    half_px: int,
    tile: tuple[int, int] = TILE,
) -> torch.Tensor:
    """The Triton twin of :func:`depth_server.optics.gather.defocus` (same arguments but the window
    half-width ``half_px`` instead of the offset table). ``tile`` = (TH, TW), powers of two."""
    reason = unavailable_reason(image.device, psf)
    if reason is not None:
        raise RuntimeError(reason)
    return _TritonDefocus.apply(image, depth_m, lens, coc_cap_px, psf, half_px, tile)
