"""A noisy RGGB sensor: linear scene radiance in, 16-bit raw mosaic out."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from defocus_common.errors import InputError
from defocus_common.validate import positive_finite


@dataclass(frozen=True)
class SensorModel:
    """How the simulated body turns light into numbers.

    Attributes:
        photons_per_unit: photo-electrons a green pixel of radiance 1.0 collects at t = 1 s, f/1 (so radiance
            1.0 at 1/4 s, f/22 fills ~80 % of the well).
        gain_dn_per_e_iso100: digital numbers per electron at ISO 100 (gain scales with ISO).
        read_noise_e: Gaussian read noise, electrons RMS.
        black_level: raw value of no light, per channel (R, G1, G2, B); white_level: the clipping value.
        channel_response: relative sensitivity of the R, G, B filters to the scene's linear RGB; the
            DNG's AsShotNeutral carries its inverse, so decoding with the as-shot white balance
            recovers the scene's colour.
    """

    photons_per_unit: float = 8.6e7
    gain_dn_per_e_iso100: float = 0.25
    read_noise_e: float = 3.0
    black_level: int = 1024
    white_level: int = 15000
    channel_response: tuple[float, float, float] = (0.55, 1.0, 0.72)

    def as_shot_neutral(self) -> tuple[float, float, float]:
        """The camera-space colour of a neutral (white) surface, normalised to green = 1."""
        r, g, b = self.channel_response
        return (r / g, 1.0, b / g)

    def expose(
        self, radiance: np.ndarray, exposure_s: float, f_number: float, iso: float, rng: np.random.Generator
    ) -> np.ndarray:
        """Raw RGGB mosaic [H, W] uint16 of linear radiance [H, W, 3] (H, W even).

        Electrons = radiance · response · photons_per_unit · t / N² (Poisson), plus read noise; then
        gain · ISO/100, black level, clipping at the white level.
        """
        t = positive_finite("exposure_s", exposure_s)
        n = positive_finite("f_number", f_number)
        gain = self.gain_dn_per_e_iso100 * positive_finite("iso", iso) / 100.0
        rgb = np.asarray(radiance, dtype=np.float64)
        h, w = rgb.shape[:2]
        if rgb.ndim != 3 or rgb.shape[2] != 3 or h % 2 or w % 2:
            raise InputError(f"radiance must have shape [H, W, 3] with even H and W, got {list(rgb.shape)}")
        mosaic = mosaic_rggb(rgb * np.asarray(self.channel_response))
        electrons = rng.poisson(np.clip(mosaic, 0.0, None) * (self.photons_per_unit * t / (n * n)))
        signal = electrons + rng.normal(0.0, self.read_noise_e, size=mosaic.shape)
        raw = np.round(signal * gain) + self.black_level
        return np.clip(raw, 0, self.white_level).astype(np.uint16)


def mosaic_rggb(rgb: np.ndarray) -> np.ndarray:
    """Sample [H, W, 3] through an RGGB Bayer pattern: R at (0, 0), G at (0, 1) and (1, 0), B at (1, 1)."""
    out = np.empty(rgb.shape[:2], dtype=rgb.dtype)
    out[0::2, 0::2] = rgb[0::2, 0::2, 0]
    out[0::2, 1::2] = rgb[0::2, 1::2, 1]
    out[1::2, 0::2] = rgb[1::2, 0::2, 1]
    out[1::2, 1::2] = rgb[1::2, 1::2, 2]
    return out
