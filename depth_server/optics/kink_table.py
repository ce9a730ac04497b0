"""A kernel's weight sum and noise at any CoC, exactly, from their values at the PSF's kinks.

Between two kinks of the disc (:meth:`~depth_server.optics.psf.RadialPSF.kinks_px`) every weight W(m; c) is linear
in the CoC c, so the weights' sum S(c) is linear there and their noise ‖W(c)‖² (with diffraction ‖W(c) ⊛ D‖², the
channels' mean, :func:`~depth_server.optics.diffraction.psf_energy`) is a quadratic: s²·‖W_a‖² + 2st·⟨W_a, W_b⟩ +
t²·‖W_b‖² with t the position between the kinks a and b, s = 1 − t. The noise weight of a normalised kernel h = W/S
is then ‖W‖²/S². A table of S, ‖W‖² and the neighbours' products ⟨W_a, W_b⟩ at every kink gives them at any CoC in a
few operations. The scorer's noise weights (:meth:`~depth_server.solver.scorer.Scorer.noise_weights`, a few depths
at a time, a thousand times a solve) were each kernel built and its noise summed: on the simulated DSLR capture with
a focus-stepped frame (diffraction modelled, 640×480) 1.16–1.19 s of a 6–8 s solve, from the tables 0.28–0.52 s,
the depth the same bit for bit.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import torch

from depth_server.optics.diffraction import Diffraction, psf_energy
from depth_server.optics.psf import get_psf, psf_kernels

CHUNK = 64  # kernels built and their noise computed at once (with diffraction, each an FFT a few times its width)
MAX_REACH_PX = 32
"""The widest kernel grid (half-width, px) tabulated: its kinks grow as r² (58 at 9 px, 283 at 21 px, a 2808×1872
frame's, 624 at 32 px), each a kernel of (2r + 1)² weights (with diffraction 0.01 / 0.03–0.04 / 0.2 s a table, once a
process). Beyond, and at a CoC past the grid's, the scorer builds the kernels it asks for."""


@dataclass(frozen=True)
class KinkTable:
    """``grid`` [K] CoCs (px, ascending, from 0 to the widest whose support fits the kernel grid): the sums S [K], the
    noise ``energy`` ‖W‖² [K] and ``cross`` ⟨W_k, W_k+1⟩ [K − 1] of the unnormalised weights there (float64 NumPy
    arrays: a solve asks for a few CoCs at a time, a thousand times, and NumPy's cost a call is a fifth of torch's)."""

    grid: np.ndarray
    sums: np.ndarray
    energy: np.ndarray
    cross: np.ndarray

    def covers(self, coc_px: np.ndarray) -> bool:
        """Whether every CoC of ``coc_px`` lies within the table."""
        return bool(np.all(coc_px <= self.grid[-1]))

    def at(self, coc_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """S(c) and ‖W(c)‖² (float64, the shape of ``coc_px``) at each CoC diameter (px, within the table)."""
        if not self.covers(coc_px):
            raise ValueError(f"a CoC of {float(np.max(coc_px)):.2f} px lies beyond the table's {self.grid[-1]:.2f} px")
        grid = self.grid
        coc = np.maximum(coc_px, 0.0)
        below = np.clip(np.searchsorted(grid, coc, side="right") - 1, 0, len(grid) - 2)
        t = np.clip((coc - grid[below]) / (grid[below + 1] - grid[below]), 0.0, 1.0)
        s = 1.0 - t
        total = self.sums[below] * s + self.sums[below + 1] * t
        power = self.energy[below] * s * s + 2.0 * self.cross[below] * s * t + self.energy[below + 1] * t * t
        return total, power


def noise_products(
    weights: torch.Tensor, diffraction: Diffraction | None, f_number: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """‖W_k‖² [K] of unnormalised kernels [K, n, n] that follow one another in c, and ⟨W_k, W_k+1⟩ [K − 1]
    (polarisation: ‖W_k + W_k+1‖² − ‖W_k‖² − ‖W_k+1‖², halved); with ``diffraction``, of W ⊛ D of ``f_number``."""
    energy = torch.cat([psf_energy(chunk, diffraction, f_number) for chunk in weights.split(CHUNK)])
    pairs = weights[:-1] + weights[1:]
    joint = torch.cat([psf_energy(chunk, diffraction, f_number) for chunk in pairs.split(CHUNK)])
    return energy, (joint - energy[:-1] - energy[1:]) / 2.0


@functools.lru_cache(maxsize=64)
def kink_table(psf_name: str, reach: int, diffraction: Diffraction | None, f_number: float) -> KinkTable:
    """The :class:`KinkTable` of the PSF ``psf_name`` (one whose weights are linear in c between its kinks) on the
    (2·``reach`` + 1)² grid (``reach`` ≤ MAX_REACH_PX), its noise that of the aperture ``f_number``'s whole PSF with
    ``diffraction``, up to the widest CoC whose support fits the grid."""
    psf = get_psf(psf_name)
    if not psf.linear_between_kinks:
        raise ValueError(f"a kink table needs a PSF whose weights are linear between its kinks, not {psf_name!r}")
    if not 1 <= reach <= MAX_REACH_PX:
        raise ValueError(f"a kink table's reach must be within 1–{MAX_REACH_PX} px, got {reach}")
    top = psf.coc_at_support_px(reach)
    grid = torch.tensor(sorted({0.0, *psf.kinks_px(top), top}), dtype=torch.float64)
    sums, energy, cross, previous = [], [], [], None
    for chunk in grid.split(CHUNK):  # each chunk's first pair with the previous chunk's last kernel
        kernels, total = psf_kernels(psf, chunk, reach)
        weights = kernels * total[:, None, None]
        block = weights if previous is None else torch.cat([previous, weights])
        block_energy, block_cross = noise_products(block, diffraction, f_number)
        sums.append(total)
        energy.append(block_energy if previous is None else block_energy[1:])
        cross.append(block_cross)
        previous = weights[-1:]
    return KinkTable(grid.numpy(), *(torch.cat(parts).numpy() for parts in (sums, energy, cross)))
