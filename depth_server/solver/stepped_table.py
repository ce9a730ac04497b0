"""The focus-stepped frame's cost on one window at any focus step, from tables of its kernels' convolutions.

The fit of the step (:func:`~.focus_step.fit_focus_step`) scores the stepped frame on one window, at each pixel's
same two mirrored depths, for every trial Δ: only the frame's lens changes, and with it each pixel's CoC c₂. Its
cross residual (:class:`~depth_server.optics.cross_residual.CrossResidual`) r = h(c₂) ⊛ A − h(c_aif) ⊛ B (A the AIF,
B the stepped frame, as they are scored) has its second part fixed by the depths alone. The first part is W(c₂) ⊛ A
over S(c₂) = ΣW, and for the disc both W and S are linear in c between two of its kinks
(:meth:`~depth_server.optics.psf.RadialPSF.kinks_px`). So tables of W(c) ⊛ A at every kink up to KINK_LIMIT_PX (and
every TABLE_STEP_PX beyond, where the hypotheses stop following the kinks too) give any trial's residual by
interpolation, exactly for the disc up to KINK_LIMIT_PX, and its noise ‖h‖² from three stored products of the two
entries around it. One inverse FFT a table entry serves the whole fit, where scoring each trial anew took one a
hypothesis and trial (the fit's 16 trials on the step scene at 640×480: 0.6–1.2 s anew, 0.12 s with the tables).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import torch

from defocus_common.lens import ThinLens
from depth_server.optics.cross_residual import CrossResidual
from depth_server.optics.kink_table import noise_products
from depth_server.optics.psf import RadialPSF, get_psf, psf_kernels
from depth_server.solver.filters import box_filter
from depth_server.solver.frames import DefocusInputs
from depth_server.solver.hypotheses import KINK_LIMIT_PX, coc_at_inverse

TABLE_STEP_PX = 0.5
"""The widest CoC step between two table entries (px): beyond KINK_LIMIT_PX, and between kinks where a PSF's weights
are not linear in c (the Gaussian's); the hypotheses' scoring step (:data:`~.folded_volume.SCORING_STEP_PX`)."""
CHUNK = 16  # table entries transformed at once: the temporaries are [CHUNK, C, H, W] of the window
HEADROOM = 1.25  # a table that must grow grows by this factor more than asked, so that it seldom grows again


def coc_grid(psf: RadialPSF, top_px: float) -> torch.Tensor:
    """[K] CoC diameters (px, float64, ascending) from 0 to the first at or beyond ``top_px``: 0, every kink of
    ``psf`` up to KINK_LIMIT_PX, then every TABLE_STEP_PX, and no two more than TABLE_STEP_PX apart. The grid up to a
    CoC is the same whatever ``top_px`` is."""
    beyond = math.ceil(max(top_px - KINK_LIMIT_PX, 0.0) / TABLE_STEP_PX) + 1
    points = sorted({0.0, *psf.kinks_px(KINK_LIMIT_PX), *(KINK_LIMIT_PX + TABLE_STEP_PX * n for n in range(beyond))})
    out = [points[0]]
    for a, b in itertools.pairwise(points):
        parts = math.ceil((b - a) / TABLE_STEP_PX - 1e-9)
        out += [a + (b - a) * i / parts for i in range(1, parts + 1)]
    last = max(next(i for i, c in enumerate(out) if c >= top_px), 1)
    return torch.tensor(out[: last + 1], dtype=torch.float64)


@dataclass(frozen=True)
class _Table:
    """W(c) ⊛ an image at each CoC of ``grid`` ([K] px): ``convolved`` [K, C, N] (W the kernel's unnormalised weights,
    N the image's pixels), ``sums`` S(c) [K], and the noise of W: ``energy`` ‖W_k‖² [K] and ``cross`` ⟨W_k, W_k+1⟩
    [K − 1] (with diffraction, of W ⊛ D), so that ‖W‖² of a CoC between two of the grid's, its W linear there, is
    theirs exactly."""

    grid: torch.Tensor
    convolved: torch.Tensor
    sums: torch.Tensor
    energy: torch.Tensor
    cross: torch.Tensor

    def at(self, coc: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """h(c) ⊛ the image ([J, C, N], float64) at each pixel n of each CoC ``coc`` ([J, N] px, within the grid), and
        ‖h(c)‖² ([J, N]): W ⊛ image and S each interpolated linearly between the grid's two CoCs around c."""
        grid = self.grid
        below = (torch.searchsorted(grid, coc.contiguous(), right=True) - 1).clamp(0, len(grid) - 2)
        t = ((coc - grid[below]) / (grid[below + 1] - grid[below])).clamp(0.0, 1.0)
        s = 1.0 - t
        pixel = torch.arange(coc.shape[-1])
        low, high = self.convolved[below, :, pixel], self.convolved[below + 1, :, pixel]  # [J, N, C]
        total = self.sums[below] * s + self.sums[below + 1] * t
        mixed = low.double().mul_(s[..., None]).add_(high.double().mul_(t[..., None])).div_(total[..., None])
        power = self.energy[below] * s * s + 2.0 * self.cross[below] * s * t + self.energy[below + 1] * t * t
        return mixed.transpose(1, 2), power / (total * total)


class SteppedCosts:
    """The focus-stepped frame of ``inputs`` (exactly one) scored at the inverse depths ``depths`` ([J, 1, H, W],
    1/m, the window's), at any lens of its (:meth:`costs`): the cost :func:`~.folded_volume.costs_at` gives it with
    that lens, box-aggregated over ``window`` px. ``shared``: the same frame's costs at other depths, whose table
    of the stepped part (which does not depend on the depths) these share."""

    def __init__(
        self, inputs: DefocusInputs, depths: torch.Tensor, window: int, *, shared: SteppedCosts | None = None
    ) -> None:
        stepped = inputs.stepped_frames
        if len(stepped) != 1:
            raise ValueError(f"stepped costs need exactly one focus-stepped frame, got {len(stepped)}")
        (aif,), (image,) = replace(inputs, frames=stepped, side="both").scored_images
        self.kernel, self.window, self.diffraction = get_psf(inputs.psf), window, inputs.diffraction
        self.f_number, self.aif = stepped[0].lens.f_number, aif
        self.depths = depths.double()
        j, _, h, w = depths.shape
        # the AIF's part, fixed by the depths: h(c_aif) ⊛ B at each pixel's depths, and its noise ‖h(c_aif)‖²
        c_aif = coc_at_inverse(inputs.aif_lens, self.depths).reshape(j, h * w)
        aif_f_number = self.diffraction.aif_f_number if self.diffraction is not None else 0.0
        self.fixed, self.fixed_energy = self._table(float(c_aif.max()), image, aif_f_number).at(c_aif)
        # the stepped part's table, made by the first trial and grown by any wider one: it does not depend on the
        # depths, so costs of the same frame at other depths (``shared``) read and grow the same
        self.tables: dict[str, _Table] = shared.tables if shared is not None else {}

    def reserve(self, lenses: Sequence[ThinLens]) -> None:
        """A table that reaches the CoC of each of ``lenses`` at every pixel's depths: one build for the trials
        between them (a CoC |1/F₂ − u|·D·v is largest at one end of a range of steps)."""
        top = max(float(coc_at_inverse(lens, self.depths).max()) for lens in lenses)
        if "stepped" not in self.tables or top > float(self.tables["stepped"].grid[-1]):
            self.tables["stepped"] = self._table(HEADROOM * top, self.aif, self.f_number)

    def costs(self, lens: ThinLens) -> torch.Tensor:
        """[J, 1, H, W]: the stepped frame's noise-normalised cost with ``lens`` at each pixel's depths (the channels'
        mean), box-aggregated over the window."""
        j, _, h, w = self.depths.shape
        self.reserve([lens])
        convolved, energy = self.tables["stepped"].at(coc_at_inverse(lens, self.depths).reshape(j, h * w))
        cost = convolved.sub_(self.fixed).square_().mean(dim=1).div_(energy + self.fixed_energy)
        return box_filter(cost.reshape(j, 1, h, w).to(self.aif.dtype), self.window)

    def _table(self, top_px: float, image: torch.Tensor, f_number: float) -> _Table:
        """The :class:`_Table` of ``image`` over :func:`coc_grid` to ``top_px``, its noise that of the aperture
        ``f_number``'s whole PSF."""
        grid = coc_grid(self.kernel, top_px)
        reach = math.ceil(self.kernel.support_px(float(grid[-1])))
        convolve = CrossResidual([image], [torch.zeros_like(image)], reach)
        kernels, sums = psf_kernels(self.kernel, grid, reach)
        weights = kernels * sums[:, None, None]
        energy, cross = noise_products(weights, self.diffraction, f_number)
        parts = []
        for chunk in weights.split(CHUNK):
            spectra = convolve.symmetric_spectra(chunk)
            parts.append(convolve(0, spectra[:, None], torch.zeros_like(spectra[:1])).flatten(2))
        return _Table(grid, torch.cat(parts), sums, energy, cross)
