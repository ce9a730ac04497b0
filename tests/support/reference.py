"""Independent brute-force references: plain numpy and Python loops, written from the paper's equations."""

from __future__ import annotations

import math

import numpy as np


def coc_px(depth_m: float, f: float, focus: float, n: float, pitch: float) -> float:
    """Paper Eq. 1: c(d) = f²/N · |d − F| / (d (F − f) s)."""
    return f * f / n * abs(depth_m - focus) / (depth_m * (focus - f) * pitch)


def disc_weight(m: float, c: float) -> float:
    """Paper Eq. 3, piecewise, as printed."""
    if m <= (c - 1.0) / 2.0:
        return 1.0
    if m <= (c + 1.0) / 2.0:
        return (c + 1.0) / 2.0 - m
    return 0.0


def gaussian_weight(m: float, c: float, sigma_floor: float = 0.25) -> float:
    sigma = math.sqrt((c / 4.0) ** 2 + sigma_floor**2)
    return math.exp(-m * m / (2.0 * sigma * sigma)) if m < 3.0 * sigma else 0.0


def coc_cap(psf: str, max_window: int, sigma_floor: float = 0.25) -> float:
    """Largest CoC whose PSF fits a square window of ``max_window`` pixels."""
    reach = (max_window - 1) // 2 + 1  # first distance outside the window along an axis
    if psf == "disc":
        return 2.0 * reach - 1.0  # (c + 1)/2 = reach
    sigma = reach / 3.0
    return 4.0 * math.sqrt(max(sigma * sigma - sigma_floor**2, 0.0))


def psf_kernel(psf: str, c: float) -> np.ndarray:
    """The normalised PSF of one source pixel on a (2R+1)² grid big enough to hold all of it."""
    weight = disc_weight if psf == "disc" else gaussian_weight
    reach = math.ceil(c) + 3
    kernel = np.zeros((2 * reach + 1, 2 * reach + 1))
    for i in range(-reach, reach + 1):
        for j in range(-reach, reach + 1):
            kernel[i + reach, j + reach] = weight(math.hypot(i, j), c)
    assert kernel[0, :].sum() == kernel[-1, :].sum() == kernel[:, 0].sum() == kernel[:, -1].sum() == 0.0
    return kernel / kernel.sum()


def scatter_defocus(aif: np.ndarray, coc: np.ndarray, psf: str = "disc", max_window: int | None = None) -> np.ndarray:
    """x_b(i, j) = Σ_(u,v) x(u, v) h(i − u, j − v; c(u, v)), by scattering every source pixel.

    ``aif`` [B, C, H, W]; ``coc`` [B, 1, H, W] in pixels, clamped to the window if one is given.
    Light that lands outside the frame is dropped.
    """
    b_n, _, h, w = aif.shape
    out = np.zeros_like(aif, dtype=np.float64)
    cap = math.inf if max_window is None else coc_cap(psf, max_window)
    for b in range(b_n):
        for u in range(h):
            for v in range(w):
                kernel = psf_kernel(psf, min(float(coc[b, 0, u, v]), cap))
                reach = kernel.shape[0] // 2
                for i in range(-reach, reach + 1):
                    for j in range(-reach, reach + 1):
                        weight = kernel[i + reach, j + reach]
                        if weight and 0 <= u + i < h and 0 <= v + j < w:
                            out[b, :, u + i, v + j] += aif[b, :, u, v] * weight
    return out
