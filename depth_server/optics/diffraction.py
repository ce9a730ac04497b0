"""Diffraction of each frame's aperture: the incoherent transfer function of a circular pupil, per colour channel.

Every frame's PSF is its geometric defocus convolved with its aperture's Airy pattern (:class:`Diffraction`), whose
optical transfer function at spatial frequency ν (cycles per pixel) is

    D(ν) = (2/π)·(acos s − s·sqrt(1 − s²)),  s = |ν| / ν_c ≤ 1 (0 beyond),  ν_c = p / (λ·N),

p the pixel pitch, λ the channel's wavelength, N the real f-number. It does not depend on depth, so the exact
cross-convolution residual keeps its form with each side also convolved with the *other* frame's diffraction:

    r = (h_b ⊛ D_b) ⊛ I_aif − (h_aif ⊛ D_aif) ⊛ I_b = h_b ⊛ (D_b ⊛ I_aif) − h_aif ⊛ (D_aif ⊛ I_b),

zero at the true depth. So each blurred frame is scored against the AIF convolved with that frame's diffraction,
and the frame against the AIF's (:meth:`Diffraction.crossed`): one fixed convolution a frame, before any stage
(the cost volume, the polish, the forward model and the Triton kernels they call see the crossed images). The
residual's noise variance becomes ‖h_b ⊛ D_b‖² + ‖h_aif ⊛ D_aif‖² (:meth:`Diffraction.kernel_energy`).

The transfer is applied to the sampled image's spectrum below Nyquist; what the sensor aliased back from above
it is not modelled (a real sensor and the simulator both have it).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F

from defocus_common.errors import InputError
from defocus_common.lens import CHANNEL_WAVELENGTHS_M, airy_diameter_px
from defocus_common.validate import positive_finite

PAD_FIRST_ZEROS = 16.0
"""The convolution pads each side by this many Airy first-zero diameters (at least 4 px): zero light beyond."""


def airy_transfer(frequency: torch.Tensor, f_number: float, pixel_pitch_m: float, wavelength_m: float) -> torch.Tensor:
    """D(|ν|) of a circular aperture at the radial spatial frequencies ``frequency`` (cycles per pixel, ≥ 0; any
    shape, float64): 1 at 0, 0 from the cutoff p/(λ·N) on."""
    s = (frequency / (pixel_pitch_m / (wavelength_m * f_number))).clamp(0.0, 1.0)
    return (2.0 / math.pi) * (torch.acos(s) - s * torch.sqrt(1.0 - s * s))


def _radial_frequency(shape: tuple[int, int], onesided: bool) -> torch.Tensor:
    fy = torch.fft.fftfreq(shape[0], dtype=torch.float64)
    fx = (torch.fft.rfftfreq if onesided else torch.fft.fftfreq)(shape[1], dtype=torch.float64)
    return torch.sqrt(fy[:, None] ** 2 + fx[None, :] ** 2)


@dataclass(frozen=True)
class Diffraction:
    """The diffraction of a scene's apertures: the pixel pitch (m, at the working resolution), the AIF frame's real
    f-number, and the wavelength (m) of each colour channel of the images it applies to."""

    pixel_pitch_m: float
    aif_f_number: float
    wavelengths_m: tuple[float, ...] = CHANNEL_WAVELENGTHS_M

    def __post_init__(self) -> None:
        positive_finite("Diffraction.pixel_pitch_m", self.pixel_pitch_m)
        positive_finite("Diffraction.aif_f_number", self.aif_f_number)
        for wavelength in self.wavelengths_m:
            positive_finite("Diffraction.wavelengths_m", wavelength)

    def for_channels(self, channels: int) -> Diffraction:
        """The same apertures for images of ``channels`` colours: RGB as they are, one (luminance) at the green's."""
        if channels == len(self.wavelengths_m):
            return self
        if channels == 1:
            return replace(self, wavelengths_m=(self.wavelengths_m[len(self.wavelengths_m) // 2],))
        raise InputError(f"diffraction has wavelengths for {len(self.wavelengths_m)} channels, the images {channels}")

    def transfer(self, f_number: float, shape: tuple[int, int], *, onesided: bool = True) -> torch.Tensor:
        """[C, H, W//2 + 1] (``onesided``, rfft2's layout) or [C, H, W] (fft2's): D of the real ``f_number`` at each
        DFT frequency of an H×W grid, per channel, float64."""
        nu = _radial_frequency(shape, onesided)
        return torch.stack([airy_transfer(nu, f_number, self.pixel_pitch_m, lam) for lam in self.wavelengths_m])

    def pad_px(self, f_number: float) -> int:
        """How far each convolution pads the frame, px."""
        widest = airy_diameter_px(f_number, self.pixel_pitch_m, max(self.wavelengths_m))
        return max(16, math.ceil(PAD_FIRST_ZEROS * widest))

    def apply(self, image: torch.Tensor, f_number: float) -> torch.Tensor:
        """``image`` [1, C, H, W] convolved with the Airy pattern of ``f_number`` per channel (zero light beyond the
        frame, as in the scatter model), same shape and dtype."""
        if image.dim() != 4 or image.shape[1] != len(self.wavelengths_m):
            raise InputError(f"image must have shape [1, {len(self.wavelengths_m)}, H, W], got {tuple(image.shape)}")
        h, w = image.shape[-2:]
        pad = self.pad_px(f_number)
        shape = (h + 2 * pad, w + 2 * pad)
        spectrum = torch.fft.rfft2(F.pad(image, (pad, pad, pad, pad)))
        otf = self.transfer(f_number, shape).to(image.device, spectrum.real.dtype)
        return torch.fft.irfft2(spectrum * otf, s=shape)[..., pad : pad + h, pad : pad + w].to(image.dtype)

    def crossed(
        self, aif: torch.Tensor, images: Sequence[torch.Tensor], f_numbers: Sequence[float]
    ) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """What each blurred frame (real ``f_numbers``) is scored with: the AIF [1, C, H, W] convolved with that
        frame's diffraction, and the frame with the AIF's (both sides then carry D_b ⊛ D_aif)."""
        aifs = [self.apply(aif, n) for n in f_numbers]
        return aifs, [self.apply(image, self.aif_f_number) for image in images]

    def kernel_energy(self, kernels: torch.Tensor, f_number: float) -> torch.Tensor:
        """‖h ⊛ D‖² of centred kernels [..., K, K] (normalised, float64), the mean over the channels, D the
        diffraction of the real ``f_number`` (Parseval on a grid wide enough for both): [...]."""
        size = kernels.shape[-1] + 2 * self.pad_px(f_number)
        spectrum = torch.fft.fft2(kernels.to(torch.float64), s=(size, size)).abs() ** 2
        weight = _mean_power(self, f_number, size).to(kernels.device)
        return (spectrum * weight).sum(dim=(-2, -1)) / (size * size)


@functools.lru_cache(maxsize=32)
def _mean_power(diffraction: Diffraction, f_number: float, size: int) -> torch.Tensor:
    """[size, size]: |D|² of ``f_number`` at each frequency of fft2's size×size grid, the channels' mean (asked once
    per hypothesis of every frame: computed once)."""
    return (diffraction.transfer(f_number, (size, size), onesided=False) ** 2).mean(dim=0)


def scored_images(
    aif: torch.Tensor, images: Sequence[torch.Tensor], f_numbers: Sequence[float], diffraction: Diffraction | None
) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """What the blurred frames (real ``f_numbers``) are scored with: without ``diffraction`` the AIF, one for all,
    and the frames as they are; with it :meth:`Diffraction.crossed`'s, one AIF each."""
    if diffraction is None:
        return [aif], list(images)
    return diffraction.crossed(aif, images, f_numbers)


def psf_energy(kernels: torch.Tensor, diffraction: Diffraction | None = None, f_number: float = 0.0) -> torch.Tensor:
    """‖h‖² of normalised kernels [..., K, K] (float64): [...]; with ``diffraction``, ‖h ⊛ D‖² of the aperture
    ``f_number``'s, the frame's whole PSF."""
    if diffraction is None:
        return (kernels.double() ** 2).sum(dim=(-2, -1))
    return diffraction.kernel_energy(kernels, f_number)
