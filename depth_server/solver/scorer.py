"""The noise-normalised cross-residual cost of the blurred frames against the AIF, at any inverse depth, and the
interpolation of that cost along a piece of the hypotheses (shared by the cost volume and the polish).

For a hypothesis u = 1/d every blurred frame's residual r = h(c_b(d)) ⊛ I_aif − h(c_aif(d)) ⊛ I_b
(:mod:`depth_server.optics.cross_residual`) is divided by ‖h_b‖² + ‖h_aif‖², its noise variance over the images'.
With diffraction (:mod:`depth_server.optics.diffraction`) each side is first convolved with the other frame's, and
each h in the noise is the whole PSF.
Between two kinks the disc's weights and their sum S are linear in c, so S_b·S_aif·r is exactly a quadratic in
1/d: three hypotheses of a piece interpolate it (by the Lagrange basis, :func:`lagrange`).
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from defocus_common.lens import ThinLens
from depth_server.optics.coc import coc_diameter_px
from depth_server.optics.cross_residual import CrossResidual
from depth_server.optics.diffraction import Diffraction, psf_energy
from depth_server.optics.kink_table import MAX_REACH_PX, kink_table
from depth_server.optics.psf import RadialPSF, get_psf, psf_kernels
from depth_server.solver.frames import DefocusInputs
from depth_server.solver.hypotheses import Hypotheses, coc_at_inverse, depth_of_inverse, inverse_depth_hypotheses

# Three evenly spaced hypotheses t = 0, 1, 2 of one piece interpolate the scaled residual, a quadratic in t, by the
# Lagrange basis L_0 = (t − 1)(t − 2)/2, L_1 = −t(t − 2), L_2 = t(t − 1)/2: its aggregated square at t is
# Σ_(i,m) L_i(t)·L_m(t)·G_im, G the aggregated products of the three residuals (six, in the order of PAIRS).
PAIRS = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))
SAMPLES_PER_STEP = 8


def lagrange(t: torch.Tensor) -> torch.Tensor:
    """[*t.shape, 3]: L_0, L_1, L_2 at ``t``."""
    return torch.stack([(t - 1) * (t - 2) / 2, -t * (t - 2), t * (t - 1) / 2], dim=-1)


def lowest_sample(values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``values.min(dim=0)`` of [S, N] (the lowest of each column and the first index where it lies; S ≥ 2), by a
    comparison a row: on the CPU torch's reduction along the first dimension takes 10–20× as long as its value alone."""
    best = values.amin(dim=0)
    before = values[0] != best  # the lowest is not yet reached at this row
    index = before.to(torch.uint8 if len(values) <= 256 else torch.int64)  # counts the rows before the lowest
    for row in values[1:-1]:
        before &= row != best
        index += before
    return best, index.long()


SAMPLES_BYTES = 8 << 20
SAMPLES_WHOLE_BYTES = 32 << 20
"""Sampled cost curves of more than SAMPLES_WHOLE_BYTES (the CPU's cache) are made and searched SAMPLES_BYTES at a
time, a block of pixels each (:func:`sample_blocks`): a whole 1126×750 frame's 17 samples a pixel are 57 MB, and
made at once they took 1.6× as long; the polish's 25 a pixel of 2808×1872, searched at once, took 0.45 GB beyond
themselves (0.22 GB by blocks, the results included). Below, blocks gain nothing that holds. The same values bit for
bit."""


def sample_blocks(samples: int, pixels: int, element_bytes: int = 4) -> list[slice]:
    """The blocks of ``pixels`` whose ``samples`` values each fill at most SAMPLES_BYTES, or one of all of them where
    they fill at most SAMPLES_WHOLE_BYTES."""
    if samples * pixels * element_bytes <= SAMPLES_WHOLE_BYTES:
        return [slice(0, pixels)]
    block = max(1, SAMPLES_BYTES // (samples * element_bytes))
    return [slice(s, s + block) for s in range(0, pixels, block)]


def refine_sampled(values: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The minimum of a curve sampled at evenly spaced ``t`` ([S]) per pixel (``values`` [S, H·W]): the lowest
    sample, moved by a parabola through it and its neighbours where both exist; its value and where it is. Searched
    a block of pixels at a time (:func:`sample_blocks`)."""
    return refine_made(lambda block: values[:, block], t, values.shape[1], values.element_size())


def refine_made(
    make: Callable[[slice], torch.Tensor], t: torch.Tensor, pixels: int, element_bytes: int = 4
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`refine_sampled` of the samples [S, H·W] that ``make(block)`` gives a block of pixels at a time (the
    blocks of :func:`sample_blocks`): a block's samples are made only when it is searched."""
    parts = [_refine_block(make(block), t) for block in sample_blocks(len(t), pixels, element_bytes)]
    value, where = (x[0] if len(x) == 1 else torch.cat(x) for x in zip(*parts, strict=True))
    return value, where


def _refine_block(values: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    best, index = lowest_sample(values)
    inner = index.clamp(1, len(t) - 2)
    below, above = (values.gather(0, (inner + d)[None])[0] for d in (-1, 1))
    usable = index == inner  # the lowest sample is the middle of the three
    bend = below - 2 * best + above
    usable &= bend > 0
    half = (below - above).mul_(0.5)
    shift = torch.where(usable, half / bend.where(usable, 1.0), 0.0).clamp_(-1, 1)
    where = t.to(values.device)[index] + shift * float(t[1] - t[0])
    return torch.where(usable, best - half.mul_(0.5).mul_(shift), best), where


class Scorer:
    """The noise-normalised cross-residual cost of the blurred frames against the AIF, at any inverse depth."""

    def __init__(
        self, aifs: Sequence[torch.Tensor], images: Sequence[torch.Tensor], lenses: Sequence[ThinLens],
        weights: Sequence[float], aif_lens: ThinLens | None, kernel: RadialPSF, reach: int,
        diffraction: Diffraction | None = None, noise_memo: dict[tuple[float, ...], torch.Tensor] | None = None,
        kernel_memo: KernelMemo | None = None,
    ) -> None:  # fmt: skip
        self.residual = CrossResidual(aifs, images, reach, padded=True)  # crops carrying the kernels' reach
        self.lenses, self.aif_lens, self.kernel, self.reach = list(lenses), aif_lens, kernel, reach
        self.diffraction = diffraction
        total = float(sum(weights))
        self.shares = [weight / total for weight in weights]
        self.noise_memo = {} if noise_memo is None else noise_memo  # shared by the scorers of one frame's tiles
        self.kernel_memo = KernelMemo() if kernel_memo is None else kernel_memo  # and so are the kernels
        self.kernel_memo.scorer_on(self.residual.shape)
        self.sharp_residuals: dict[int, torch.Tensor] = {}  # each frame's residual where both kernels are the delta

    def noise_weights(self, inverse: torch.Tensor) -> torch.Tensor:
        """[frames, S]: share_j / ((S_b·S_aif)²·(‖h_b‖² + ‖h_aif‖²)) at the inverse depths [S]: the factor that turns
        the square of a frame's scaled residual (below) into its share of the noise-normalised cost. With diffraction
        each h is the whole PSF, the disc convolved with its aperture's Airy pattern."""
        key = tuple(inverse.tolist())
        if key not in self.noise_memo:
            self.noise_memo[key] = self._noise_weights(inverse)
        return self.noise_memo[key]

    def _noise_weights(self, inverse: torch.Tensor) -> torch.Tensor:
        # (S_b·S_aif)²·(‖h_b‖² + ‖h_aif‖²) = S_aif²·‖W_b‖² + S_b²·‖W_aif‖², W = S·h the unnormalised weights
        diffraction = self.diffraction
        depth = depth_of_inverse(inverse.detach().cpu().double()).numpy()
        s_aif, w_aif = self._sum_and_noise(self.aif_lens, depth, diffraction.aif_f_number if diffraction else 0.0)
        out = []
        for lens, share in zip(self.lenses, self.shares, strict=True):
            s_b, w_b = self._sum_and_noise(lens, depth, lens.f_number)
            out.append(share / (s_aif**2 * w_b + s_b**2 * w_aif))
        return torch.from_numpy(np.stack(out))

    def _sum_and_noise(self, lens: ThinLens | None, depth_m: np.ndarray, f_number: float) -> tuple[np.ndarray, ...]:
        """S and ‖W‖² (float64 [S]; with diffraction ‖W ⊛ D‖² of ``f_number``) of ``lens``'s kernels (None: the
        pinhole's delta) at the depths [S] (m): from the PSF's :func:`~depth_server.optics.kink_table.kink_table`
        where its weights are linear between kinks (the disc) and the table covers the CoCs, else from each kernel
        built. NumPy: the scorer asks for a few depths at a time, a thousand times a solve."""
        coc = np.zeros_like(depth_m) if lens is None else coc_diameter_px(depth_m, lens)
        f_number = f_number if self.diffraction is not None else 0.0
        if self.kernel.linear_between_kinks and self.reach <= MAX_REACH_PX:
            table = kink_table(self.kernel.name, self.reach, self.diffraction, f_number)
            if table.covers(coc):
                return table.at(coc)
        h, total = psf_kernels(self.kernel, torch.from_numpy(coc), self.reach)
        return total.numpy(), (psf_energy(h, self.diffraction, f_number) * total**2).numpy()

    def scaled_residuals(self, inverse: torch.Tensor) -> list[torch.Tensor]:
        """Each frame's residual [1, C, H, W] at one inverse depth ([1]) times both kernels' weight sums, S_b·S_aif·r:
        within a piece it is a quadratic in 1/d (exactly so for the disc, whose W and S are linear in c). Where both
        kernels are the delta (each CoC within a pixel) r is the same at every such depth: computed once a frame."""
        h_aif, s_aif = self._own_kernel(self.aif_lens, inverse)
        aif_spectrum: torch.Tensor | None = None
        sharp_aif = _is_delta(h_aif)
        out = []
        for j, lens in enumerate(self.lenses):
            h_b, s_b = self._own_kernel(lens, inverse)
            sharp = sharp_aif and _is_delta(h_b)
            scale = float(s_b * s_aif)
            r = self.sharp_residuals.get(j) if sharp else None
            if r is None:
                if aif_spectrum is None:
                    aif_spectrum = self._spectrum(self.aif_lens, inverse, h_aif)
                spectrum = self._spectrum(lens, inverse, h_b)
                if not sharp:  # scaled as it is made: no second pass over it
                    out.append(self.residual(j, spectrum, aif_spectrum, scale))
                    continue
                r = self.sharp_residuals[j] = self.residual(j, spectrum, aif_spectrum)
            out.append(r * scale)
        return out

    def _own_kernel(self, lens: ThinLens | None, inverse: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """:func:`psf_kernels` of ``lens`` at one inverse depth ([1]), as wide as its own support (not the reach
        of the widest): the weights beyond it are zero, and its spectrum costs its width. Built once a plan."""
        key = (lens, float(inverse[0]))
        if key not in self.kernel_memo.kernels:
            coc = coc_at_inverse(lens, inverse)
            width = min(self.reach, math.ceil(self.kernel.support_px(float(coc[0]))))
            self.kernel_memo.kernels[key] = psf_kernels(self.kernel, coc, width)
        return self.kernel_memo.kernels[key]

    def _spectrum(self, lens: ThinLens | None, inverse: torch.Tensor, kernel: torch.Tensor) -> torch.Tensor:
        """The spectrum of ``lens``'s kernel at ``inverse`` on this scorer's FFT grid (``kernel`` is that kernel,
        :meth:`_own_kernel`): taken from the plan's other tiles of the same grid where one has it."""
        key = (lens, float(inverse[0]), self.residual.dtype, self.residual.device)
        return self.kernel_memo.spectrum(self.residual.shape, key, lambda: self.residual.symmetric_spectra(kernel)[0])


class KernelMemo:
    """The kernels of a scoring plan's hypotheses (each lens's, by inverse depth) and their spectra on each tile's
    FFT grid, shared by the plan's scorers: a full working frame's tiles sweep the same hypotheses on grids of
    one size (at 2808×1872 two grids, of 10 and 25 tiles), and built per tile the kernels and spectra took a tenth of
    the volume. Spectra are held only for a grid that a second scorer has come to (a frame swept whole would only
    hold memory), up to ``budget_bytes``, the least recently used let go first: a tile sweeps about a hundred
    hypotheses, three spectra each of 0.4 MB there, and a budget below the tiles' working set is a cycle that an LRU
    misses through (128 MB kept 32 % of the 2808×1872 volume's spectra from being built, 256 MB 67 %)."""

    def __init__(self, budget_bytes: int = 0) -> None:
        self.budget_bytes = budget_bytes
        self.kernels: dict[tuple[ThinLens | None, float], tuple[torch.Tensor, torch.Tensor]] = {}
        self._scorers: dict[tuple[int, int], int] = {}  # scorers made on each grid
        self._spectra: OrderedDict[tuple, torch.Tensor] = OrderedDict()
        self._bytes = 0

    @property
    def held_bytes(self) -> int:
        """The bytes of the spectra held."""
        return self._bytes

    def scorer_on(self, grid: tuple[int, int]) -> None:
        """Count a scorer on the FFT ``grid``."""
        self._scorers[grid] = self._scorers.get(grid, 0) + 1

    def spectrum(self, grid: tuple[int, int], key: tuple, build: Callable[[], torch.Tensor]) -> torch.Tensor:
        """The spectrum on ``grid`` held under ``key``, or ``build()``'s, then held if the grid is shared."""
        held = self._spectra.get((grid, *key))
        if held is not None:
            self._spectra.move_to_end((grid, *key))
            return held
        spectrum = build()
        if self._scorers.get(grid, 0) < 2 or spectrum.nbytes > self.budget_bytes:
            return spectrum
        self._spectra[(grid, *key)] = spectrum
        self._bytes += spectrum.nbytes
        while self._bytes > self.budget_bytes and self._spectra:
            _, dropped = self._spectra.popitem(last=False)
            self._bytes -= dropped.nbytes
        return spectrum


def _is_delta(kernel: torch.Tensor) -> bool:
    """Whether a normalised kernel [1, K, K] is the delta: all its weight at its centre (W₀/S is exactly 1 then)."""
    r = kernel.shape[-1] // 2
    return float(kernel[0, r, r]) == 1.0


@dataclass(frozen=True)
class ScoringPlan:
    """The hypotheses of a depth range, the PSF, how far its kernels reach (px) and the largest CoC (px)."""

    hypotheses: Hypotheses
    kernel: RadialPSF
    reach: int
    largest_coc: float
    noise_memo: dict[tuple[float, ...], torch.Tensor] = field(default_factory=dict, compare=False, repr=False)
    kernel_memo: KernelMemo = field(default_factory=KernelMemo, compare=False, repr=False)

    def scorer(self, inputs: DefocusInputs, aifs: Sequence[torch.Tensor], images: Sequence[torch.Tensor]) -> Scorer:
        """The scorer of ``inputs``' frames, scored as ``aifs`` and ``images`` (crops of the frame padded by the
        kernels' reach, :func:`~.volume_tiles.tile_scorers`); every scorer of this plan shares the noise weights it
        has computed."""
        return Scorer(aifs, images, inputs.lenses, inputs.weights, inputs.aif_lens, self.kernel, self.reach,
                      inputs.diffraction, self.noise_memo, self.kernel_memo)  # fmt: skip


def plan_scoring(inputs: DefocusInputs, step_px: float) -> ScoringPlan:
    """The hypotheses of ``inputs``' depth range (a CoC step of ``step_px``) and the reach of every kernel of them."""
    lenses, aif_lens = inputs.lenses, inputs.aif_lens
    kernel = get_psf(inputs.psf)
    hypotheses = inverse_depth_hypotheses(
        inputs.kernel_lenses, inputs.side, inputs.near_m, inputs.far_m, step_px, kernel
    )
    largest_coc = float(max(coc_at_inverse(lens, hypotheses.inverse_depth).max() for lens in [*lenses, aif_lens]))
    budget = SPECTRA_BYTES_PER_PIXEL * inputs.aif.shape[-2] * inputs.aif.shape[-1]
    return ScoringPlan(hypotheses, kernel, math.ceil(kernel.support_px(largest_coc)), largest_coc,
                       kernel_memo=KernelMemo(budget))  # fmt: skip


SPECTRA_BYTES_PER_PIXEL = 48
"""The kernel memo's budget for spectra, bytes per pixel of the frame: 256 MB at 2808×1872, a tenth of that solve's
peak; 15 MB at 640×480, whose polish tiles share one grid (a flat 256 MB raised that solve's peak from 0.68 to
0.80 GB)."""
