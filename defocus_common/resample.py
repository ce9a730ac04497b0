"""Exact resampling of a band-limited image through a similarity: how the simulated body moves a frame and how the
solve's self-calibration moves it back.

A :class:`Similarity` maps a pixel x of one frame (x right, y down, origin at the first pixel's centre) to
``scale · R(θ) · (x − c) + c + shift`` in another, c the image centre and R(θ) the roll counter-clockwise as seen
(y points down, so R = [[cos θ, sin θ], [−sin θ, cos θ]] in (x, y)). :func:`sample` evaluates an image at those
points: the shift and the roll's three shears (Paeth) as Fourier phase ramps along one axis, the scale as the
image's Fourier series evaluated at the scaled positions. Each line is transformed with its mirror image appended,
so that its period has no jump at the ends to ring from (a jump would spread ripples of a few thousandths over the
whole frame, as large as what defocus changes). The borders are mirrored for the resampling and cropped after, so
pixels within the motion of an edge hold mirrored content.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import fft

from defocus_common.errors import InputError

SCALE_FLOOR = 1e-7
"""A scale within this of 1 is resampled as 1: it moves no pixel of a 20-megapixel frame by 0.001 px."""


@dataclass(frozen=True)
class Similarity:
    """x ↦ scale · R(rotation_deg) · (x − c) + c + shift_px, about the image centre c (module docstring)."""

    shift_px: tuple[float, float] = (0.0, 0.0)
    rotation_deg: float = 0.0
    scale: float = 1.0

    @property
    def is_identity(self) -> bool:
        return self.shift_px == (0.0, 0.0) and self.rotation_deg == 0.0 and self.scale == 1.0

    def matrix(self) -> np.ndarray:
        """[2, 2]: scale · R(θ) acting on (x, y)."""
        t = math.radians(self.rotation_deg)
        return self.scale * np.array([[math.cos(t), math.sin(t)], [-math.sin(t), math.cos(t)]])

    def inverse(self) -> Similarity:
        """The similarity that undoes this one: x = A⁻¹ (y − c − shift) + c."""
        back = -np.linalg.inv(self.matrix()) @ np.asarray(self.shift_px, dtype=np.float64)
        return Similarity((float(back[0]), float(back[1])), -self.rotation_deg, 1.0 / self.scale)

    def largest_motion_px(self, shape: tuple[int, int]) -> float:
        """How far this moves the farthest pixel of an image of ``shape`` (H, W): one of the corners."""
        return self.distance_px(Similarity(), shape)

    def distance_px(self, other: Similarity, shape: tuple[int, int]) -> float:
        """How far apart this and ``other`` put the farthest pixel of an image of ``shape`` (H, W)."""
        h, w = shape
        corners = np.array([[x, y] for x in (-(w - 1) / 2, (w - 1) / 2) for y in (-(h - 1) / 2, (h - 1) / 2)])
        a, b = (corners @ s.matrix().T + np.asarray(s.shift_px) for s in (self, other))
        return float(np.max(np.hypot(*(a - b).T)))


def sample(image: np.ndarray, similarity: Similarity, dtype: type[np.floating] = np.float64) -> np.ndarray:
    """``image`` [H, W, C] evaluated at ``similarity``(x) for every pixel x: out(x) = image(similarity(x)), exact
    for a band-limited image (module docstring); a new array of ``dtype``, which the transforms work in (float32:
    half the memory and about half the time, to within 1e-6 of the image's peak)."""
    if np.ndim(image) != 3:
        raise InputError(f"image must have shape [H, W, C], got {list(np.shape(image))}")
    if dtype not in (np.float32, np.float64):
        raise InputError(f"dtype must be float32 or float64, got {dtype!r}")
    if similarity.is_identity:
        return np.array(image, dtype=dtype)
    h, w = np.shape(image)[:2]
    least = math.ceil(similarity.largest_motion_px((h, w))) + 8
    pad_y, pad_x = _fast_padding(h, least), _fast_padding(w, least)
    out = np.pad(np.asarray(image, dtype=dtype), ((pad_y, pad_y), (pad_x, pad_x), (0, 0)), mode="reflect")
    dx, dy = similarity.shift_px
    # out(x) = image(x + shift): the content moves by −shift (y first: the x-shift then joins the first x-shear).
    # Each pass works on ``out`` in place.
    if dy != 0.0:
        _shift_along(out, axis=0, amounts=np.full(out.shape[1], -dy))
    theta = math.radians(similarity.rotation_deg)
    shear = math.tan(-theta / 2.0)
    if dx != 0.0 or theta != 0.0:
        _shift_along(out, axis=1, amounts=_across(out, 1) * shear - dx)
    if theta != 0.0:
        # out(x) = prev(R(θ)(x − c) + c) is the content rolled by −θ: x-shear, y-shear, x-shear (Paeth)
        _shift_along(out, axis=0, amounts=_across(out, 0) * -math.sin(-theta))
        _shift_along(out, axis=1, amounts=_across(out, 1) * shear)
    if abs(similarity.scale - 1.0) > SCALE_FLOOR:
        _scale_along(out, 1, similarity.scale)
        _scale_along(out, 0, similarity.scale)
    return out[pad_y : pad_y + h, pad_x : pad_x + w]


def _fast_padding(n: int, least: int) -> int:
    """The padding p ≥ ``least`` on each side of a line of ``n`` pixels whose even extension, 2·(n + 2p) long, has a
    fast FFT length (factors 2, 3, 5): one with a large prime factor takes several times longer (2808 px padded by
    11 px: 5660 = 4·5·283, 6× slower than 5760)."""
    pad = least
    while fft.next_fast_len(2 * (n + 2 * pad), real=True) != 2 * (n + 2 * pad):
        pad += 1
    return pad


def _across(image: np.ndarray, axis: int) -> np.ndarray:
    """The centred coordinate of each line along ``axis`` (px): a shear moves each line by a multiple of it."""
    across = image.shape[1 - axis]
    return np.arange(across, dtype=np.float64) - (across - 1) / 2.0


def _shift_along(image: np.ndarray, axis: int, amounts: np.ndarray) -> None:
    """Each line along ``axis`` of ``image`` [H, W, C] (float32 or float64, in place) moved by its own amount (px,
    toward higher indices), by a Fourier phase ramp on the line's even extension (the line, then itself reversed),
    whose period has no jump to ring from. A channel at a time: the spectra of a 20-megapixel frame's three channels
    at once take a gigabyte."""
    n = image.shape[axis]
    frequency = np.fft.rfftfreq(2 * n)  # cycles per pixel
    ramp = np.exp(-2j * np.pi * np.multiply.outer(amounts, frequency)).astype(_complex(image))  # [lines, frequencies]
    ramp = ramp if axis == 1 else ramp.T
    for c in range(image.shape[2]):
        spectrum = fft.rfft(_even(image[..., c], axis), axis=axis, workers=-1)
        spectrum *= ramp
        lines = fft.irfft(spectrum, n=2 * n, axis=axis, workers=-1)
        image[..., c] = lines[:n] if axis == 0 else lines[:, :n]  # the line itself, without its mirror image


def _scale_along(image: np.ndarray, axis: int, scale: float) -> None:
    """line[j] ← line(scale · (j − c) + c) along ``axis`` of ``image`` [H, W, C] (float32 or float64, in place): the
    Fourier series of the line's even extension evaluated there."""
    n = image.shape[axis]
    centre = (n - 1) / 2.0
    positions = scale * (np.arange(n, dtype=np.float64) - centre) + centre
    frequency = np.fft.rfftfreq(2 * n)
    weights = np.full(frequency.shape, 2.0 / (2 * n))
    weights[0] = weights[-1] = 1.0 / (2 * n)  # the mean and the Nyquist term (a cosine) appear once
    basis = (np.exp(2j * np.pi * np.multiply.outer(positions, frequency)) * weights).astype(_complex(image))
    for c in range(image.shape[2]):  # a channel at a time, as _shift_along
        spectrum = np.moveaxis(fft.rfft(_even(image[..., c], axis), axis=axis, workers=-1), axis, 0)  # [freq., line]
        spectrum[-1] = spectrum[-1].real  # a cosine at Nyquist: its sine part is not in the samples
        image[..., c] = np.moveaxis(np.tensordot(basis, spectrum, axes=(1, 0)).real, 0, axis)


def _complex(image: np.ndarray) -> type[np.complexfloating]:
    """The complex type of ``image``'s spectra (float32: complex64)."""
    return np.complex64 if image.dtype == np.float32 else np.complex128


def _even(image: np.ndarray, axis: int) -> np.ndarray:
    """The image followed by itself reversed along ``axis``: periodic without a jump."""
    return np.concatenate([image, np.flip(image, axis=axis)], axis=axis)
