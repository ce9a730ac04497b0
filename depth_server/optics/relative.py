"""The AIF's own defocus: a blurred frame modelled as the AIF blurred by a *relative* PSF.

The f/22 frame is not a pinhole image: at depth d its CoC is c_a(d) = r · c_b(d), r = N_b / N_aif. The
blurred frame x_b = x ⊛ h(c_b) is modelled as x_aif ⊛ h(c_rel) = x ⊛ h(c_a) ⊛ h(c_rel), with c_rel the
diameter for which h(c_a) ⊛ h(c_rel) is closest to h(c_b). Second moments add under convolution, so
to first order c_rel² = c_b² − c_a²; we fit the kernels themselves instead, weighting the error of
their spectra by 1/|ω|² (the power spectrum of natural images), on the integer pixel grid with the
PSF as rendered (its one-pixel rim matters at small c). On the TUM frame simulated at f/22 + f/8 the
fitted c_rel gave a median depth ratio of 1.00 where moment matching gave 1.06 and ignoring the AIF's
blur 0.96 (bench/dfd_bench.py measures all three).

To render the relative model with the exact scatter operator, each pixel is given the depth at
which the blurred frame's own lens has CoC c_rel (:func:`depth_with_coc`), on the pixel's side of
the focus plane.
"""

from __future__ import annotations

import functools
import math

import torch

from defocus_common.errors import InputError
from defocus_common.lens import ThinLens
from depth_server.optics.coc import coc_diameter_px
from depth_server.optics.psf import RadialPSF, get_psf

_FINE_STEP_PX, _COARSE_STEP_PX, _COARSE_FROM_PX = 0.25, 1.0, 8.0  # c_rel(c_b) is near-linear for large c
_CANDIDATES = 25


def psf_kernel(psf: RadialPSF | str, coc_px: torch.Tensor, reach: int) -> torch.Tensor:
    """Normalised PSFs [..., 2·reach+1, 2·reach+1] (float64) for the CoC diameters in ``coc_px``."""
    kernel = get_psf(psf)
    offsets = torch.arange(-reach, reach + 1, dtype=torch.float64)
    dist = torch.sqrt(offsets[:, None] ** 2 + offsets[None, :] ** 2)
    coc = coc_px.to(torch.float64)[..., None, None].expand(*coc_px.shape, *dist.shape)
    weight = kernel.weight(dist, coc.clone())
    return weight / weight.sum(dim=(-2, -1), keepdim=True)


def kernel_mismatch(
    psf: RadialPSF | str, coc_blurred_px: float, ratio: float, coc_rel_px: torch.Tensor
) -> torch.Tensor:
    """1/|ω|²-weighted squared spectral error of h(r·c_b) ⊛ h(c_rel) against h(c_b), per candidate c_rel."""
    reach = math.ceil(get_psf(psf).support_px(coc_blurred_px)) + 1
    n = 4 * reach + 3  # odd, and past the linear convolution of two kernels: no wrap-around, no Nyquist column
    target = torch.fft.rfft2(psf_kernel(psf, torch.tensor(coc_blurred_px), reach), s=(n, n))
    aif = torch.fft.rfft2(psf_kernel(psf, torch.tensor(ratio * coc_blurred_px), reach), s=(n, n))
    rel = torch.fft.rfft2(psf_kernel(psf, coc_rel_px, reach), s=(n, n))
    # The centred kernels' spectra carry the same phase (a shift by `reach`); the product carries it twice.
    fy, fx = torch.fft.fftfreq(n, dtype=torch.float64)[:, None], torch.fft.rfftfreq(n, dtype=torch.float64)[None, :]
    phase = torch.exp(2j * math.pi * reach * (fx + fy))
    error = aif * rel * phase - target
    weight = 1.0 / (fx**2 + fy**2 + n**-2)
    weight[:, 1:] *= 2.0  # the columns the half spectrum leaves out mirror these
    return (error.real**2 + error.imag**2).mul_(weight).sum(dim=(-2, -1))


@functools.lru_cache(maxsize=32)
def _table(psf_name: str, ratio: float, max_coc_px: float) -> tuple[torch.Tensor, torch.Tensor]:
    psf = get_psf(psf_name)
    fine = torch.arange(0.0, min(_COARSE_FROM_PX, max_coc_px + _FINE_STEP_PX), _FINE_STEP_PX, dtype=torch.float64)
    top = max(max_coc_px + _COARSE_STEP_PX, _COARSE_FROM_PX)
    coarse = torch.arange(_COARSE_FROM_PX, top, _COARSE_STEP_PX, dtype=torch.float64)
    blurred = torch.cat([fine, coarse])
    relative = torch.zeros_like(blurred)
    for i, c_b in enumerate(blurred.tolist()):
        if c_b <= 1.0:
            relative[i] = c_b  # below one pixel both PSFs are deltas
            continue
        lo = 0.8 * math.sqrt(max(c_b * c_b * (1.0 - ratio * ratio), 0.0))
        candidates = torch.linspace(lo, c_b, _CANDIDATES, dtype=torch.float64)
        error = kernel_mismatch(psf, c_b, ratio, candidates)
        k = int(error.argmin())
        if 0 < k < _CANDIDATES - 1:  # a parabola through the best candidate and its neighbours
            e0, e1, e2 = (float(error[j]) for j in (k - 1, k, k + 1))
            curvature = e0 - 2 * e1 + e2
            shift = 0.5 * (e0 - e2) / curvature if curvature > 0 else 0.0
            relative[i] = candidates[k] + max(-0.5, min(0.5, shift)) * (candidates[1] - candidates[0])
        else:
            relative[i] = candidates[k]
    return blurred, torch.cummax(relative, 0).values  # monotone, as c_b is


class RelativeBlur:
    """c_rel(c_b) for a blurred frame at f-number N_b beside an AIF at N_aif (``ratio`` = N_b / N_aif),
    tabulated for c_b up to ``max_coc_px`` and interpolated (differentiable in c_b)."""

    def __init__(self, psf: RadialPSF | str, ratio: float, max_coc_px: float) -> None:
        if not 0.0 <= ratio < 1.0:
            raise InputError(f"the blurred frame's f-number must be below the AIF's (N_b/N_aif < 1), got {ratio:.3g}")
        self.psf = get_psf(psf)
        self.ratio = ratio
        self.blurred, self.relative = _table(self.psf.name, round(ratio, 6), float(math.ceil(max_coc_px)))

    def relative_coc(self, coc_blurred_px: torch.Tensor) -> torch.Tensor:
        xs = self.blurred.to(coc_blurred_px.device, coc_blurred_px.dtype)
        ys = self.relative.to(coc_blurred_px.device, coc_blurred_px.dtype)
        x = coc_blurred_px.clamp(0.0, float(xs[-1]))
        i = torch.searchsorted(xs, x.detach().contiguous()).clamp(1, len(xs) - 1)
        t = (x - xs[i - 1]) / (xs[i] - xs[i - 1])
        return ys[i - 1] + t * (ys[i] - ys[i - 1])


def depth_with_coc(coc_px: torch.Tensor, lens: ThinLens, far: torch.Tensor | bool) -> torch.Tensor:
    """The depth (m) at which ``lens`` has CoC ``coc_px``, beyond the focus distance where ``far`` else before it.

    Beyond focus the CoC tends to f²/(N (F − f) s) at infinity, so ``coc_px`` must stay below it there.
    """
    k, focus = lens.coc_scale_px, lens.focus_distance_m
    ratio = coc_px / k
    far = torch.as_tensor(far, device=coc_px.device)
    return torch.where(far, focus / (1.0 - ratio.clamp_max(1.0 - 1e-6)), focus / (1.0 + ratio))


def relative_depth_for_render(depth_m: torch.Tensor, blurred_lens: ThinLens, relative: RelativeBlur) -> torch.Tensor:
    """The depth map to hand :func:`render_defocus` with ``blurred_lens`` so that it renders, from the AIF,
    the relative PSF of every pixel instead of the blurred frame's full one."""
    c_rel = relative.relative_coc(coc_diameter_px(depth_m, blurred_lens))
    return depth_with_coc(c_rel, blurred_lens, depth_m > blurred_lens.focus_distance_m)
