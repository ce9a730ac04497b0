"""The exact two-frame data term of depth from defocus: the cross-convolution residual.

For a patch of constant depth, the AIF is I_aif = h_aif ⊛ x and a blurred frame I_b = h_b ⊛ x (x the sharp
image, h the PSFs of the two apertures at that depth). Convolution commutes, so

    r = h_b ⊛ I_aif − h_aif ⊛ I_b = h_b ⊛ h_aif ⊛ x − h_aif ⊛ h_b ⊛ x = 0

at the true depth for *any* PSF — disc, Gaussian, the polygon of a real aperture — and for any blur the
two frames share (demosaicing, the lens's own softness). With white noise of variance σ² in both images,
r carries noise of variance σ²·(‖h_b‖² + ‖h_aif‖²) (each ‖h‖² :func:`~depth_server.optics.diffraction.psf_energy`,
tabulated over the CoC by :func:`kernel_energy`): dividing r² by it makes the
expected cost of pure noise the same for every pair of kernels.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from scipy import fft

from depth_server.optics.diffraction import Diffraction, psf_energy
from depth_server.optics.psf import RadialPSF, get_psf, psf_kernels

ENERGY_STEP_PX = 0.01
JOINT_SPECTRA_BYTES = 8 << 20
"""Up to this many bytes of an image's spectra (all its channels) the residual is made for every channel at once."""


@functools.lru_cache(maxsize=16)
def _energy_table(psf_name: str, top_px: float, diffraction: Diffraction | None, f_number: float) -> torch.Tensor:
    coc = torch.arange(0.0, top_px + 2 * ENERGY_STEP_PX, ENERGY_STEP_PX, dtype=torch.float64)
    reach = math.ceil(get_psf(psf_name).support_px(float(coc[-1])))
    chunks = coc.split(256)
    return torch.cat([psf_energy(psf_kernels(psf_name, c, reach)[0], diffraction, f_number) for c in chunks])


def kernel_energy(
    psf: str | RadialPSF, coc_px: torch.Tensor, top_px: float, diffraction: Diffraction | None = None,
    f_number: float = 0.0,
) -> torch.Tensor:  # fmt: skip
    """‖h(c)‖² of the normalised kernel at every CoC diameter in ``coc_px`` (any shape, ≤ ``top_px``), from a table
    every ENERGY_STEP_PX, interpolated linearly: differentiable in c. With ``diffraction``, ‖h(c) ⊛ D‖² of the
    aperture ``f_number``'s (:func:`~depth_server.optics.diffraction.psf_energy`)."""
    key = (get_psf(psf).name, float(math.ceil(top_px)), diffraction, f_number if diffraction is not None else 0.0)
    table = _energy_table(*key).to(coc_px.device, coc_px.dtype)
    position = (coc_px / ENERGY_STEP_PX).clamp(0.0, len(table) - 1.0)
    below = position.detach().floor().clamp(max=len(table) - 2).long()
    t = position - below
    return table[below] * (1.0 - t) + table[below + 1] * t


class CrossResidual:
    """h_b ⊛ I_aif − h_aif ⊛ I_b for each blurred frame, for any pair of centred kernels up to ``reach``.

    Each image's spectrum is computed once (zero padding: the convolutions are linear, not circular, and a
    source outside the frame contributes nothing, as in the scatter model); each call costs one inverse FFT.

    Args:
        aifs: the all-in-focus image [1, C, H, W], one for every blurred frame (with diffraction, the AIF convolved
            with that frame's: :meth:`~depth_server.optics.diffraction.Diffraction.crossed`) or one for all.
        images: the blurred frames, same shape.
        reach: the largest kernel half-width any call will use (kernels are [2·r+1, 2·r+1], r ≤ reach).
        padded: the images already carry ``reach`` px around what is scored (a crop of a larger frame, or zeros
            at its edges), which the residual leaves out: it is then [H − 2·reach, W − 2·reach].
    """

    def __init__(
        self, aifs: Sequence[torch.Tensor], images: Sequence[torch.Tensor], reach: int, padded: bool = False
    ) -> None:
        if len(aifs) not in (1, len(images)):
            raise ValueError(f"{len(aifs)} AIF images for {len(images)} blurred frames: give one, or one each")
        height, width = aifs[0].shape[-2:]
        self.padded = padded
        self.height, self.width = (height - 2 * reach, width - 2 * reach) if padded else (height, width)
        self.reach = reach
        # fast FFT lengths (factors 2, 3, 5), as the resampler's
        self.shape = (
            fft.next_fast_len(self.height + 2 * reach, real=True),
            fft.next_fast_len(self.width + 2 * reach, real=True),
        )
        self.device, self.dtype = aifs[0].device, aifs[0].dtype
        self.aifs = [self._spectrum(aif) for aif in aifs]
        self.images = [self._spectrum(image) for image in images]
        self._cosines: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}  # per half-width: symmetric_spectra's bases

    def _spectrum(self, image: torch.Tensor) -> torch.Tensor:
        (sh, sw), r = self.shape, self.reach
        before = 0 if self.padded else r  # the zeros before the frame (a padded one carries its own)
        h, w = image.shape[-2:]
        return torch.fft.rfft2(F.pad(image, (before, sw - w - before, before, sh - h - before)))

    def kernel_spectrum(self, kernel: torch.Tensor) -> torch.Tensor:
        """rfft2 of a centred kernel [2·r+1, 2·r+1] placed with its centre at (0, 0) of the padded frame."""
        r = kernel.shape[-1] // 2
        if r > self.reach:
            raise ValueError(f"a kernel of half-width {r} px is wider than this residual's reach {self.reach} px")
        full = torch.zeros(self.shape, dtype=torch.float64)
        full[: 2 * r + 1, : 2 * r + 1] = kernel
        return torch.fft.rfft2(torch.roll(full, (-r, -r), (0, 1)).to(self.device, self.dtype))

    def symmetric_spectra(self, kernels: torch.Tensor) -> torch.Tensor:
        """The spectra [N, Hs, Ws/2+1] (real) of centred kernels [N, 2·r+1, 2·r+1] that are even in both axes
        (radial PSFs on the pixel grid): then the DFT is Σ h(i, j)·cos(ω_y i)·cos(ω_x j), two small matrix
        products instead of one FFT of the padded frame per kernel, over the offsets 0…r once the kernel is folded
        onto them (cos is even). Equal to :meth:`kernel_spectrum`'s real part."""
        r = kernels.shape[-1] // 2
        if r not in self._cosines:
            offsets = torch.arange(0, r + 1, dtype=torch.float64)
            (sh, sw), half = self.shape, self.shape[1] // 2 + 1
            cos_y = torch.cos(2 * torch.pi * torch.outer(offsets, torch.arange(sh, dtype=torch.float64)) / sh)
            cos_x = torch.cos(2 * torch.pi * torch.outer(offsets, torch.arange(half, dtype=torch.float64)) / sw)
            self._cosines[r] = (cos_y.T.contiguous(), cos_x)
        cos_y_t, cos_x = self._cosines[r]
        full = kernels.to(torch.float64)
        rows = full[..., r:, :].clone()  # offsets 0…r, each row −i added to row i
        rows[..., 1:, :] += full[..., :r, :].flip(-2)
        folded = rows[..., r:].clone()
        folded[..., 1:] += rows[..., :r].flip(-1)
        return (cos_y_t @ folded @ cos_x).to(self.device, self.dtype)

    def __call__(
        self, frame: int, blurred_spectrum: torch.Tensor, aif_spectrum: torch.Tensor, scale: float = 1.0
    ) -> torch.Tensor:
        """The residual [1, C, H, W] (contiguous) of blurred frame ``frame`` for two kernels given as spectra
        (:meth:`kernel_spectrum`, or the real ones of :meth:`symmetric_spectra`; [N, 1, …] spectra give [N, C, H, W]),
        times ``scale``.

        Past JOINT_SPECTRA_BYTES of the images' spectra a channel at a time: on the CPU the products and the inverse
        FFT of one channel of a whole 1126×750 frame run 1.5× faster than of three at once (8.1–8.8 ms against
        12.5–13.0 ms), where a 640×480 frame or a tile gains nothing that holds; the same values bit for bit."""
        aif = self.aifs[frame if len(self.aifs) > 1 else 0]
        image, r = self.images[frame], self.reach
        rows, cols = slice(r, r + self.height), slice(r, r + self.width)
        if aif.numel() * aif.element_size() <= JOINT_SPECTRA_BYTES:
            crossed = aif * blurred_spectrum
            crossed.sub_(image * aif_spectrum)  # in place: one frame-sized temporary fewer
            return torch.fft.irfft2(crossed, s=self.shape)[..., rows, cols] * scale
        out: torch.Tensor | None = None
        for c in range(aif.shape[1]):
            crossed = aif[:, c : c + 1] * blurred_spectrum
            crossed.sub_(image[:, c : c + 1] * aif_spectrum)
            part = torch.fft.irfft2(crossed, s=self.shape)[..., rows, cols]
            if out is None:
                out = torch.empty(
                    (*part.shape[:-3], aif.shape[1], *part.shape[-2:]), device=self.device, dtype=self.dtype
                )
            torch.mul(part, scale, out=out[..., c : c + 1, :, :])
        assert out is not None
        return out
