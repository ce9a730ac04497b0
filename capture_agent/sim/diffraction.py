"""Diffraction of the simulated lens's aperture, in plain numpy: the Fraunhofer pattern of its pupil.

Written from the physics, independently of ``depth_server.optics.diffraction`` (which multiplies the sampled
image's spectrum by the analytic transfer function of a circular pupil); the tests hold the two against each
other. Here the point spread function is |FT(pupil)|² (incoherent light): at an image distance z ≈ f the pattern
of a pupil of diameter D at wavelength λ scales with λ·N (N = f/D). Its spectrum is the pupil's autocorrelation
(Wiener–Khinchin), which is counted on a sampled pupil: the grid points it shares with itself moved by each lag,
the lag of one sample standing for the grid's lowest frequency. Each working pixel integrates the pattern over its
area (its sinc transfer). The scene on the working grid is taken as band-limited (as a real body's 2×2-binned
frames nearly are), so what the grid records is that pattern low-passed to the grid's Nyquist: the kernel keeps
the pattern's spectrum below it.
"""

from __future__ import annotations

import math

import numpy as np

from defocus_common.errors import InputError
from defocus_common.lens import CHANNEL_WAVELENGTHS_M

MIN_PUPIL_SAMPLES = 48  # across the pupil's diameter: its rim drawn finely enough for the pattern's rings
EXTENT_FIRST_ZEROS = 48  # the kernel spans at least this many first-zero diameters (the far rings fold back in)


def airy_kernel(f_number: float, pixel_pitch_m: float, wavelength_m: float) -> np.ndarray:
    """The diffraction PSF of a circular aperture at ``f_number`` on pixels of ``pixel_pitch_m``, integrated over
    each pixel's area and band-limited to the pixel grid: float64 [K, K], K odd, centred, summing to 1."""
    for name, value in (("f_number", f_number), ("pixel_pitch_m", pixel_pitch_m), ("wavelength_m", wavelength_m)):
        if not (math.isfinite(value) and value > 0):
            raise InputError(f"{name} must be finite and > 0, got {value}")
    pixels_per_lambda_n = pixel_pitch_m / (wavelength_m * f_number)
    zero_px = 2.44 / pixels_per_lambda_n  # the first zero's diameter in pixels
    extent = math.ceil(max(EXTENT_FIRST_ZEROS * zero_px, 33.0, MIN_PUPIL_SAMPLES / pixels_per_lambda_n))
    extent += 1 - extent % 2  # odd: a centre pixel
    # The grid's frequencies are k/extent cycles per pixel, |k| ≤ extent//2: the pupil's autocorrelation at lags of
    # k samples when the pupil is sampled extent·p/(λN) times across its diameter.
    lags = np.arange(-(extent // 2), extent // 2 + 1)
    spectrum = _pupil_autocorrelation(extent * pixels_per_lambda_n / 2.0, lags)
    pixel_area = np.sinc(lags / extent)  # the transfer of each pixel's square aperture, per axis
    spectrum = spectrum * pixel_area[:, None] * pixel_area[None, :]
    kernel = np.fft.fftshift(np.fft.ifft2(np.fft.ifftshift(spectrum))).real
    return kernel / kernel.sum()


def _pupil_autocorrelation(radius: float, lags: np.ndarray) -> np.ndarray:
    """The number of the integer grid points (i, j), i² + j² ≤ radius², that the pupil shares with itself moved by
    (``lags[a]``, ``lags[b]``): float64 [L, L]. Counted row by row: each row of the pupil is one run of points."""
    rows = np.arange(-math.floor(radius), math.floor(radius) + 1)
    half = np.floor(np.sqrt(radius * radius - rows.astype(np.float64) ** 2)).astype(np.int64)  # row i: |j| ≤ half
    out = np.empty((lags.size, lags.size))
    for a, dy in enumerate(lags):
        moved = np.full(rows.size, -1, np.int64)  # the moved pupil's half-width on each row; -1: no points there
        lo, hi = max(0, -dy), min(rows.size, rows.size - dy)
        moved[lo:hi] = half[lo + dy : hi + dy]
        start = np.maximum(-half[None, :], -moved[None, :] + lags[:, None])
        stop = np.minimum(half[None, :], moved[None, :] + lags[:, None])
        shared = np.where(moved[None, :] >= 0, np.maximum(stop - start + 1, 0), 0)
        out[a] = shared.sum(axis=1)
    return out


def diffract(image: np.ndarray, f_number: float, pixel_pitch_m: float) -> np.ndarray:
    """The optical image [H, W, C] (C of 1 or 3: R, G, B) convolved per channel with the aperture's diffraction
    (:func:`airy_kernel` at each channel's wavelength); light spread past the frame is lost, as in
    :func:`~capture_agent.sim.optics.render_defocus`. float32 [H, W, C]."""
    image = np.asarray(image, dtype=np.float64)
    if image.ndim != 3 or image.shape[2] not in (1, 3):
        raise InputError(f"image must have shape [H, W, 1 or 3], got {list(image.shape)}")
    wavelengths = CHANNEL_WAVELENGTHS_M if image.shape[2] == 3 else CHANNEL_WAVELENGTHS_M[1:2]
    h, w = image.shape[:2]
    out = np.empty_like(image)
    for c, wavelength in enumerate(wavelengths):
        kernel = airy_kernel(f_number, pixel_pitch_m, wavelength)
        half = kernel.shape[0] // 2
        shape = (h + 2 * half, w + 2 * half)  # a linear convolution: the padded product holds it whole
        full = np.fft.irfft2(np.fft.rfft2(image[..., c], shape) * np.fft.rfft2(kernel, shape), shape)
        out[..., c] = full[half : half + h, half : half + w]
    return out.astype(np.float32)
