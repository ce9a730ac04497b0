"""The two fits that measure one blurred frame against the AIF (:mod:`.self_calibration` runs them): a robust
Gauss–Newton fit of the gains, vignetting and similarity over the low-passed, decimated frames
(:class:`Level`), and the phase of their cross-power spectrum, which refines the shift and roll
(:func:`refine_by_phase`). Pixels near clipped light or the frame's edges are left out (:func:`usable`)."""

from __future__ import annotations

import math

import cv2
import numpy as np
from scipy import ndimage

from defocus_common.resample import Similarity, sample

VIGNETTING_TERMS = 3
"""The relative illumination is 1 + Σ b_k ρ^(2k), k = 1…3 (the usual vignetting polynomial: even in ρ, 1 at the
centre)."""
LOWPASS_PER_COC = 2.0
"""The low-pass σ is this times the widest CoC the depth range allows (so the PSFs' differences fall below 1 %)."""
LOWPASS_MIN_PX = 6.0
"""... and at least this (px)."""
CLIP_TOLERANCE = 2e-3
CLIP_PLATEAU_PX = 16
"""Pixels within CLIP_TOLERANCE of a channel's brightest value count as clipped where this many share it."""
ITERATIONS = 40
"""Levenberg–Marquardt steps on the coarse cells at most (they converge in 10–20)."""
CLIPPED_SHARE = 0.005
"""A cell whose low-pass window draws more than this share of its weight from clipped pixels is left out."""
EDGE_SLACK_PX = 4
"""Beyond half the widest CoC, pixels this near the edges are left out too (a frame moved by a few pixels)."""
CELLS_PER_SIGMA = 2.5
"""The fit runs on cells of about σ / this a side (the low-pass keeps nothing finer)..."""
FINE_CELLS_PER_SIGMA = 5.0
FINE_ITERATIONS = 4
"""... then takes this many steps on cells half as large, which alias less."""
SCALE_FLOOR_PX = 0.01
"""A scale that moves the corners by less than this is taken as 1."""
PHASE_ROLL_PX = 0.25
"""A roll that moves the corners by more than this is turned back before the phase refinement."""
PHASE_TRUST_PX = 0.2
"""The low-pass fit is good to a few hundredths of a pixel: a phase refinement beyond this is not believed."""
PHASE_BAND_MAX = 0.25
"""The phase refinement of the shift uses frequencies below this (cycles/px) at most."""
COARSE_CELLS, FINE_CELLS = 12_000, 40_000
"""At most this many cells a level (larger cells on a larger frame), so that the fit's time stays bounded."""


def lowpass_sigma_px(max_coc_px: float, shape: tuple[int, int]) -> float:
    """The low-pass σ (px) for a bracket whose widest CoC is ``max_coc_px``: LOWPASS_PER_COC times it, at least
    LOWPASS_MIN_PX, at most a twelfth of the shorter side."""
    return float(min(max(LOWPASS_PER_COC * max_coc_px, LOWPASS_MIN_PX), min(shape) / 12.0))


class Level:
    """The fit on cells of q×q pixels: the low-passed AIF (times each power of ρ², since the field multiplies the
    frame before the low-pass does), the frame's low-pass as splines, and the residual with its Jacobian."""

    def __init__(
        self, aif: np.ndarray, frame: np.ndarray, usable: tuple[np.ndarray, np.ndarray], sigma_px: float,
        cells_per_sigma: float, most_cells: int,
    ) -> None:  # fmt: skip
        h, w = self.shape = aif.shape[:2]
        q = self.q = cell_size(sigma_px, cells_per_sigma, most_cells, (h, w))
        sigma = sigma_px / q
        rho2 = rho_squared((h, w), np.arange(h), np.arange(w))
        inside, clipped = usable
        ok = _cells(inside, q)[..., 0] > 1 - 1e-9
        self.a_terms = np.stack([_lowpass(_cells(aif * rho2[..., None] ** k, q), ok, sigma)[0]
                                 for k in range(VIGNETTING_TERMS + 1)])  # fmt: skip
        self.b_low, fill = _lowpass(_cells(frame, q), ok, sigma)
        # near clipped light the frames' local means differ by what the clipping took: such cells are left out
        near_clipped = _lowpass(_cells(clipped, q), ok, sigma)[0][..., 0] > CLIPPED_SHARE
        ch, cw = fill.shape
        rows, cols = np.arange(ch) * q + (q - 1) / 2.0, np.arange(cw) * q + (q - 1) / 2.0
        self.yy, self.xx = np.meshgrid(rows - (h - 1) / 2.0, cols - (w - 1) / 2.0, indexing="ij")
        self.scale = float(self.a_terms[0].mean())
        self.valid = (fill > 0.5) & ~near_clipped & (self.a_terms[0].mean(-1) > 1e-6 * self.scale)
        # the frame's low-pass and fill as cubic splines; its gradient per full-resolution pixel, linearly
        self.splines = [ndimage.spline_filter(c, order=3, mode="nearest") for c in (*np.moveaxis(self.b_low, -1, 0),
                                                                                     fill)]  # fmt: skip
        grad_y, grad_x = np.gradient(self.b_low, axis=(0, 1))
        self.gradients = [*np.moveaxis(grad_x / q, -1, 0), *np.moveaxis(grad_y / q, -1, 0)]

    def gain_guess(self) -> np.ndarray:
        """log of the median ratio of the low-passed frame to the AIF, per channel: where the fit starts."""
        a, b = self.a_terms[0][self.valid], self.b_low[self.valid]
        return np.log(np.maximum(np.median(b / np.maximum(a, 1e-12), axis=0), 1e-6))

    def residual(self, p: np.ndarray, jacobian: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """r [ch, cw, 3] over the cells, which cells count, and ∂r/∂p [ch, cw, 3, 10]."""
        (h, w), q = self.shape, self.q
        ch, cw = self.valid.shape
        tx, ty, theta, s = p[0], p[1], p[2], math.exp(p[3])
        gain = np.exp(p[4:7])
        # P(x) = s·R(θ)(x − c) + c + t in the frame's pixels, then in its cells' grid
        rx = s * (math.cos(theta) * self.xx + math.sin(theta) * self.yy)
        ry = s * (-math.sin(theta) * self.xx + math.cos(theta) * self.yy)
        at = np.stack([(ry + (h - 1) / 2.0 + ty - (q - 1) / 2.0) / q, (rx + (w - 1) / 2.0 + tx - (q - 1) / 2.0) / q])
        sampled = [ndimage.map_coordinates(c, at, order=3, mode="nearest", prefilter=False) for c in self.splines]
        model = gain * (self.a_terms[0] + np.tensordot(p[7:], self.a_terms[1:], axes=(0, 0)))
        r = (np.stack(sampled[:3], axis=-1) - model) / self.scale
        v, u = at
        counts = self.valid & (u >= 0.5) & (u <= cw - 1.5) & (v >= 0.5) & (v <= ch - 1.5) & (sampled[3] > 0.5)
        if not jacobian:
            return r, counts, None
        grads = [ndimage.map_coordinates(c, at, order=1, mode="nearest") for c in self.gradients]
        bx, by = np.stack(grads[:3], axis=-1), np.stack(grads[3:], axis=-1)
        rxc, ryc = rx[..., None], ry[..., None]
        columns = [bx, by, bx * ryc - by * rxc, bx * rxc + by * ryc]  # ∂/∂tx, ∂/∂ty, ∂/∂θ, ∂/∂log s
        columns += [-model * (np.arange(3) == c) for c in range(3)]  # ∂/∂log g_c
        columns += [-gain * self.a_terms[k + 1] for k in range(VIGNETTING_TERMS)]  # ∂/∂b_k
        return r, counts, np.stack(columns, axis=-1) / self.scale

    def fit(self, p: np.ndarray, iterations: int, free_scale: bool = False) -> np.ndarray:
        """Robust (Cauchy-weighted) Levenberg–Marquardt steps from ``p``; the scale stays where ``p`` has it unless
        ``free_scale`` (frames of one focus distance share their magnification: a free scale would only take up
        what defocus does to the low-pass toward the edges)."""
        damping = 1e-3
        free = np.ones(p.size, dtype=bool)
        free[3] = free_scale
        for _ in range(iterations):
            r, counts, jac = self.residual(p, jacobian=True)
            rv, jv = r[counts].reshape(-1), jac[counts].reshape(-1, p.size)[:, free]
            weights = 1.0 / (1.0 + (rv / (2.0 * robust_sigma(rv))) ** 2)  # a moved subject pulls little
            jw = jv * weights[:, None]
            normal, rhs = jw.T @ jv, -(jw.T @ rv)
            current = float((weights * rv * rv).sum())
            while True:
                step = np.zeros(p.size)
                step[free] = np.linalg.solve(normal + damping * np.diag(np.diag(normal)), rhs)
                rt, counts_t, _ = self.residual(p + step)
                kept = (counts_t[counts][:, None] & np.ones(3, dtype=bool)).reshape(-1)
                if float((weights * rt[counts].reshape(-1) ** 2)[kept].sum()) <= current or damping > 1e6:
                    break
                damping *= 10.0
            p, damping = p + step, max(damping / 10.0, 1e-7)
            if np.abs(step[:2]).max() < 1e-4 and abs(step[2]) < 1e-7 and np.abs(step[3:]).max() < 1e-6:
                break
        return p


def rho_squared(shape: tuple[int, int], rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """[len(rows), len(cols)]: (distance from the image centre over the corner's)² at those pixel coordinates."""
    h, w = shape
    cy, cx = (h - 1) / 2.0, (w - 1) / 2.0
    corner2 = cx * cx + cy * cy
    x, y = np.asarray(cols, np.float64)[None] - cx, np.asarray(rows, np.float64)[:, None] - cy
    return (x * x + y * y) / corner2


def cell_size(sigma_px: float, cells_per_sigma: float, most_cells: int, shape: tuple[int, int]) -> int:
    """The side (px) of a level's cells: about σ / ``cells_per_sigma``, large enough for at most ``most_cells``."""
    return max(1, int(sigma_px / cells_per_sigma), math.ceil(math.sqrt(shape[0] * shape[1] / most_cells)))


def usable(
    aif: np.ndarray, frame: np.ndarray, max_coc_px: float, shift_px: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """[H, W, 1] each, on the AIF's pixels: where the frames' light can be compared, 1 (0 within a CoC and
    EDGE_SLACK_PX of the edges, where a blurred frame's light depends on what lies beyond them: lost, or seen by it
    alone); and 1 within a CoC of a pixel clipped in either frame (the frame's at ``shift_px`` from the AIF's)."""
    reach = math.ceil(max_coc_px / 2.0) + 1
    dx, dy = (round(float(v)) for v in shift_px)
    theirs = np.roll(_clipped(frame), (-dy, -dx), axis=(0, 1))  # near enough: the mask is grown by a CoC
    clipped = _clipped(aif) | theirs
    if clipped.any():
        clipped = ndimage.maximum_filter(clipped, size=2 * reach + 1)
    inside = np.zeros(aif.shape[:2])
    band = reach + EDGE_SLACK_PX
    inside[band:-band, band:-band] = 1.0
    return inside[..., None], clipped[..., None].astype(np.float64)


def _clipped(image: np.ndarray) -> np.ndarray:
    """[H, W] bool: pixels whose value in some channel sits on that channel's clipping plateau (within
    CLIP_TOLERANCE of its brightest value, shared by CLIP_PLATEAU_PX or more pixels: one brightest pixel is not
    clipping)."""
    out = np.zeros(image.shape[:2], dtype=bool)
    for c in range(image.shape[-1]):
        channel = image[..., c]
        top = channel >= (1.0 - CLIP_TOLERANCE) * float(channel.max())
        if int(top.sum()) >= CLIP_PLATEAU_PX:
            out |= top
    return out


def _cells(image: np.ndarray, q: int) -> np.ndarray:
    """[H // q, W // q, C]: the mean over q×q cells (float64)."""
    h, w, _ = image.shape
    h, w = h - h % q, w - w % q
    rows = np.add.reduceat(np.asarray(image[:h, :w], dtype=np.float64), np.arange(0, h, q), axis=0)
    return np.add.reduceat(rows, np.arange(0, w, q), axis=1) / (q * q)  # 2.6× faster than a 5-D mean


def _lowpass(cells: np.ndarray, ok: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """The Gaussian low-pass [h, w, C] of the cells that hold no clipped pixel (``ok`` [h, w]), normalised by how
    much of each window they fill, so that the edges need no padding; and that fill over an all-good window's
    [h, w], 0 where under half."""
    m = ok.astype(np.float64)
    weight = _blur(m, sigma)
    low = np.stack([_blur(cells[..., c] * m, sigma) for c in range(cells.shape[-1])], axis=-1)
    low /= np.maximum(weight, 1e-12)[..., None]
    fill = weight / np.maximum(_blur(np.ones_like(m), sigma), 1e-12)
    return low, np.where(fill > 0.5, fill, 0.0)


def _blur(image: np.ndarray, sigma: float) -> np.ndarray:
    """A Gaussian low-pass [h, w] with zeros beyond the edges (the caller normalises by the fill)."""
    return ndimage.gaussian_filter(image, sigma, mode="constant", truncate=3.0)


def phase_shift(q: int, aif: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """The translation (x, y) in pixels that carries the AIF onto the frame: OpenCV's phase correlation of their
    luminance averaged over q×q cells, Hann-windowed."""
    a, b = _cells(aif, q).mean(-1), _cells(frame, q).mean(-1)
    window = cv2.createHanningWindow(a.shape[::-1], cv2.CV_64F)
    (dx, dy), _ = cv2.phaseCorrelate(a, b, window)
    return np.array([dx, dy]) * q


def refine_by_phase(
    aif: np.ndarray, frame: np.ndarray, p: np.ndarray, max_coc_px: float, outliers: np.ndarray | None
) -> np.ndarray:
    """The shift and roll of ``p`` refined from the phase of the cross-power spectrum (:func:`_phase_residual`)
    between the AIF's luminance and the frame's, the frame rolled by the whole pixels of the shift and its gain
    and vignetting divided out: the shift from the whole frame, the roll from how the shift differs between the
    left and right halves and between the top and bottom ones. The ``outliers`` (what the low-pass fit could not
    explain) are left out; a refinement that moves a corner by more than PHASE_TRUST_PX is not trusted (the
    low-pass fit is kept: a large roll, or something the phase cannot see)."""
    h, w = aif.shape[:2]
    whole = np.round(p[:2]).astype(int)
    field_ = 1.0 + sum(b * rho_squared((h, w), np.arange(h), np.arange(w)) ** (k + 1) for k, b in enumerate(p[7:]))
    luminance = frame.mean(-1)
    turned = abs(p[2]) * math.hypot(w, h) / 2.0 > PHASE_ROLL_PX
    if turned:  # turned back first (exactly), so that what is left is nearly a shift everywhere
        luminance = sample(luminance[..., None], Similarity((0.0, 0.0), math.degrees(p[2])), np.float32)[..., 0]
    # rolled(x) = frame(R(x − c) + c + whole) (R the roll where turned): the AIF's x, up to what is left
    rolled = np.roll(luminance, (-whole[1], -whole[0]), axis=(0, 1)) / (field_ * float(np.exp(p[4:7]).mean()))
    a = aif.mean(-1)
    keep = np.ones((h, w), dtype=bool)
    margin = int(np.abs(whole).max()) + 1
    keep[:margin], keep[-margin:], keep[:, :margin], keep[:, -margin:] = False, False, False, False
    if outliers is not None:
        keep &= ~outliers
    a, rolled = (np.where(keep, x, ndimage.uniform_filter(x, 31)) for x in (a, rolled))
    halves = (np.s_[:, : w // 2], np.s_[:, w // 2 :], np.s_[: h // 2], np.s_[h // 2 :])  # left, right, top, bottom
    left, right, top, bottom = (_phase_residual(a[s], rolled[s], max_coc_px) for s in halves)
    shift = whole + _phase_residual(a, rolled, max_coc_px)
    # a roll θ moves (x, y) about the centre by (θ·y, −θ·x): the halves' centres sit w/4 and h/4 from it
    roll = 0.5 * ((left[1] - right[1]) / (w / 2.0) + (bottom[0] - top[0]) / (h / 2.0)) + (p[2] if turned else 0.0)
    if max(np.abs(shift - p[:2]).max(), abs(roll - p[2]) * math.hypot(w, h) / 2.0) > PHASE_TRUST_PX:
        return p
    out = p.copy()
    out[:2], out[2] = shift, roll
    return out


def _phase_residual(aif: np.ndarray, moved: np.ndarray, max_coc_px: float) -> np.ndarray:
    """What is left of the shift (x, y) between two luminance images [H, W] once one is moved onto the other: the
    slope of the phase of their cross-power spectrum, fitted (weighted by its magnitude) below half the first zero
    of the widest disc's transfer function. That function is real and positive there, so the phase is the shift
    alone — at frequencies some fifteen times those the low-pass keeps, which is what makes it precise."""
    h, w = aif.shape
    window = np.outer(np.hanning(h), np.hanning(w))
    cross = np.fft.rfft2((aif - aif.mean()) * window) * np.conj(np.fft.rfft2((moved - moved.mean()) * window))
    fy, fx = np.meshgrid(np.fft.fftfreq(h), np.fft.rfftfreq(w), indexing="ij")
    radius = np.hypot(fx, fy)
    band = (radius > 0) & (radius < min(PHASE_BAND_MAX, 0.61 / max(max_coc_px, 1.0)))
    weight = np.sqrt(np.abs(cross[band]))
    design = 2.0 * np.pi * np.stack([fx[band], fy[band]], axis=-1) * weight[:, None]
    return np.linalg.lstsq(design, np.angle(cross[band]) * weight, rcond=None)[0]


def robust_sigma(values: np.ndarray) -> float:
    """1.4826 × the median absolute deviation, never 0."""
    if values.size == 0:
        return 1.0
    return max(float(1.4826 * np.median(np.abs(values - np.median(values)))), 1e-9)
