"""Point spread functions of a defocused thin lens, as radial weights of the CoC diameter.

A PSF here is radial: the unnormalised weight W(m; c) of a target pixel at distance m (pixels) from
its source pixel, for a source whose CoC diameter is c (pixels). The forward model divides by the sum
of W over the integer offsets, so every source pixel spreads unit flux. W is zero for m ≥ the PSF's
support radius, which is what bounds the gather window.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import torch

from defocus_common.errors import InputError


class RadialPSF(Protocol):
    """What the defocus operator needs to know of a PSF."""

    name: str

    def weight(self, dist_px: float, coc_px: torch.Tensor) -> torch.Tensor:
        """Unnormalised weight W(m; c) at distance ``dist_px`` for CoC diameters ``coc_px`` (any shape)."""
        ...

    def weight_dcoc(self, dist_px: float, coc_px: torch.Tensor) -> torch.Tensor:
        """∂W/∂c at distance ``dist_px``, same shape as ``coc_px``."""
        ...

    def support_px(self, coc_px: float) -> float:
        """Support radius R(c): W(m; c) = 0 for every m ≥ R(c). Non-decreasing in c; elementwise on tensors."""
        ...

    def coc_at_support_px(self, radius_px: float) -> float:
        """The largest CoC diameter whose support radius is at most ``radius_px`` (inverse of support_px)."""
        ...


@dataclass(frozen=True)
class DiscPSF:
    """Uniform disc of diameter c with a one-pixel linear fall-off at its rim (the paper's Eq. 3).

    W = 1 for m ≤ (c−1)/2, (c+1)/2 − m on the rim, 0 beyond — that is W = clamp((c+1)/2 − m, 0, 1).
    A CoC below one pixel leaves only the source pixel itself: the PSF is then a delta.
    """

    name: str = "disc"

    # (c + 1)/2 − m, written to allocate one temporary: these run once per distance on full images.
    def weight(self, dist_px: float, coc_px: torch.Tensor) -> torch.Tensor:
        return torch.add(coc_px, 1.0 - 2.0 * dist_px).mul_(0.5).clamp_(0.0, 1.0)

    def weight_dcoc(self, dist_px: float, coc_px: torch.Tensor) -> torch.Tensor:
        rim = torch.add(coc_px, 1.0 - 2.0 * dist_px).mul_(0.5)
        return ((rim > 0.0) & (rim < 1.0)).to(coc_px.dtype).mul_(0.5)

    def support_px(self, coc_px: float) -> float:
        return 0.5 * (coc_px + 1.0)

    def coc_at_support_px(self, radius_px: float) -> float:
        return 2.0 * radius_px - 1.0


@dataclass(frozen=True)
class GaussianPSF:
    """Isotropic Gaussian, the paper's ablation, with σ matched to the disc's second moment.

    A uniform disc of diameter c has a per-axis standard deviation of c/4, so
    σ(c) = sqrt((c/4)² + σ₀²); the floor σ₀ (default 0.25 px) keeps σ > 0 in focus. The Gaussian is
    truncated at m < 3σ, so an in-focus pixel (3σ₀ < 1) is a delta, as with the disc.
    """

    sigma_floor_px: float = 0.25
    name: str = "gaussian"

    def _sigma(self, coc_px: torch.Tensor) -> torch.Tensor:
        return torch.sqrt((0.25 * coc_px) ** 2 + self.sigma_floor_px**2)

    def weight(self, dist_px: float, coc_px: torch.Tensor) -> torch.Tensor:
        sigma = self._sigma(coc_px)
        inside = (dist_px < 3.0 * sigma).to(coc_px.dtype)
        return torch.exp(-(dist_px * dist_px) / (2.0 * sigma * sigma)) * inside

    def weight_dcoc(self, dist_px: float, coc_px: torch.Tensor) -> torch.Tensor:
        # dW/dc = W · m² / σ³ · dσ/dc, with dσ/dc = c / (16 σ).
        sigma2 = (0.25 * coc_px) ** 2 + self.sigma_floor_px**2
        return self.weight(dist_px, coc_px) * (dist_px * dist_px) * coc_px / (16.0 * sigma2 * sigma2)

    def support_px(self, coc_px: float) -> float:
        return 3.0 * ((0.25 * coc_px) ** 2 + self.sigma_floor_px**2) ** 0.5

    def coc_at_support_px(self, radius_px: float) -> float:
        sigma = radius_px / 3.0
        return 4.0 * math.sqrt(max(sigma * sigma - self.sigma_floor_px**2, 0.0))


PSFS: dict[str, RadialPSF] = {"disc": DiscPSF(), "gaussian": GaussianPSF()}


def get_psf(psf: str | RadialPSF) -> RadialPSF:
    """Resolve a PSF by name (``"disc"`` or ``"gaussian"``) or pass an instance through."""
    if isinstance(psf, str):
        try:
            return PSFS[psf]
        except KeyError:
            raise InputError(f"psf must be one of {sorted(PSFS)}, got {psf!r}") from None
    return psf
