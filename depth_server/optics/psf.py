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
    linear_between_kinks: bool
    """Whether every weight is linear in c between two kinks (:meth:`kinks_px`): then so is the weights' sum, and their
    noise is a quadratic there (:mod:`~depth_server.optics.kink_table`)."""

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

    def kinks_px(self, max_coc_px: float) -> list[float]:
        """The CoC diameters in (0, ``max_coc_px``] at which the kernel on the pixel grid is not smooth in c (a
        weight starts, stops or jumps at some pixel distance), ascending. Between two of them every weight is
        smooth in c, so a residual sampled at them and between them is well interpolated."""
        ...


@dataclass(frozen=True)
class DiscPSF:
    """Uniform disc of diameter c with a one-pixel linear fall-off at its rim (the paper's Eq. 3).

    W = 1 for m ≤ (c−1)/2, (c+1)/2 − m on the rim, 0 beyond — that is W = clamp((c+1)/2 − m, 0, 1).
    A CoC below one pixel leaves only the source pixel itself: the PSF is then a delta.
    """

    name: str = "disc"
    linear_between_kinks: bool = True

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

    def kinks_px(self, max_coc_px: float) -> list[float]:
        # W = clamp((c + 1)/2 − m, 0, 1) bends where (c + 1)/2 − m is 0 or 1: c = 2m ∓ 1.
        kinks = {2.0 * m + e for m in grid_distances((max_coc_px + 1.0) / 2.0) for e in (-1.0, 1.0)}
        return sorted(c for c in kinks if 0.0 < c <= max_coc_px)


@dataclass(frozen=True)
class GaussianPSF:
    """Isotropic Gaussian, the paper's ablation, with σ matched to the disc's second moment.

    A uniform disc of diameter c has a per-axis standard deviation of c/4, so
    σ(c) = sqrt((c/4)² + σ₀²); the floor σ₀ (default 0.25 px) keeps σ > 0 in focus. The Gaussian is
    truncated at m < 3σ, so an in-focus pixel (3σ₀ < 1) is a delta, as with the disc.
    """

    sigma_floor_px: float = 0.25
    name: str = "gaussian"
    linear_between_kinks: bool = False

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

    def kinks_px(self, max_coc_px: float) -> list[float]:
        # The truncation at 3σ: a weight jumps in where 3σ(c) passes a pixel distance.
        kinks = {
            self.coc_at_support_px(m)
            for m in grid_distances(self.support_px(max_coc_px))
            if m > 3 * self.sigma_floor_px
        }
        return sorted(c for c in kinks if 0.0 < c <= max_coc_px)


def grid_distances(radius_px: float) -> list[float]:
    """The distinct distances sqrt(i² + j²) ≤ ``radius_px`` between pixels of the integer grid, ascending."""
    reach = math.floor(radius_px)
    squares = {i * i + j * j for i in range(reach + 1) for j in range(i, reach + 1)}
    return [math.sqrt(q) for q in sorted(squares) if q <= radius_px * radius_px]


PSFS: dict[str, RadialPSF] = {psf.name: psf for psf in (DiscPSF(), GaussianPSF())}
"""Every PSF by name; its keys are ``defocus_common.solve_options.PSF_NAMES`` (the torch-free list the options and
the agent offer)."""


def psf_kernels(psf: str | RadialPSF, coc_px: torch.Tensor, reach: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The normalised kernels [*coc_px.shape, 2·reach+1, 2·reach+1] (float64) of the CoC diameters ``coc_px`` on the
    pixel grid, centred, and their weights' sums ΣW [*coc_px.shape] (the normaliser of each source pixel)."""
    kernel = get_psf(psf)
    offsets = torch.arange(-reach, reach + 1, dtype=torch.float64)
    dist = torch.sqrt(offsets[:, None] ** 2 + offsets[None, :] ** 2)
    coc = coc_px.to(torch.float64)[..., None, None].expand(*coc_px.shape, *dist.shape).clone()
    weight = kernel.weight(dist, coc)
    total = weight.sum(dim=(-2, -1))
    return weight / total[..., None, None], total


def get_psf(psf: str | RadialPSF) -> RadialPSF:
    """Resolve a PSF by name (``"disc"`` or ``"gaussian"``) or pass an instance through."""
    if isinstance(psf, str):
        try:
            return PSFS[psf]
        except KeyError:
            raise InputError(f"psf must be one of {sorted(PSFS)}, got {psf!r}") from None
    return psf
