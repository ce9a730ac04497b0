"""Each blurred frame's gain, vignetting and position measured against the AIF, so that a real bracket — whose
frames carry a few % more or less light than their metadata says, darker corners at wide apertures, and a camera
that moved by a fraction of a pixel between shots — reaches the cost volume as the ideal one would.

Physics: a normalised PSF keeps the local mean, so frames low-passed well beyond the widest CoC agree whatever the
depth, up to what this module estimates. With x an AIF pixel (x right, y down) and ρ its distance from the image
centre over the corner's, the low-passed frame B̄ and AIF Ā satisfy

    B̄(P(x)) = g_c · (1 + b₁ρ² + b₂ρ⁴ + b₃ρ⁶) · Ā(x)

for the channel gains g_c (the light the frame got over what its metadata says), a relative illumination field
(the frame's vignetting over the AIF's; 1 at the centre) and a similarity P (:class:`Similarity`: shift, roll,
scale). The shift starts from OpenCV's phase correlation of the two frames (so a large shift is found too); a
robust Gauss–Newton fit over the low-passed, decimated images refines all ten numbers, and the phase of the
frames' cross-power spectrum below the widest disc's first zero refines the shift. Saturated pixels and the
pixels near them are left out, and so are those the fit cannot explain (a subject that moved): those are marked
(:attr:`FrameCalibration.outliers`) for the confidence map.

:func:`calibrate_frame` measures, :func:`corrected_frame` moves the frame onto the AIF's pixels (exact
band-limited resampling, :mod:`defocus_common.resample`) and divides out gain and vignetting.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from scipy import ndimage

from defocus_common.errors import InputError
from defocus_common.resample import Similarity, sample

VIGNETTING_TERMS = 3
"""The relative illumination is 1 + Σ b_k ρ^(2k), k = 1…3 (the usual vignetting polynomial: even in ρ, 1 at the
centre)."""
LOWPASS_PER_COC = 2.0
"""The low-pass σ is this times the widest CoC the depth range allows (so the PSFs' differences fall below 1 %)."""
LOWPASS_MIN_PX = 6.0
CLIP_TOLERANCE = 2e-3
CLIP_PLATEAU_PX = 16
"""Pixels within CLIP_TOLERANCE of a channel's brightest value count as clipped where this many share it."""
ITERATIONS = 40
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
EDGE_MARGIN_SIGMAS = 2.0
"""Cells nearer the frame's edges than this many low-pass σ are left out of the fit."""
OUTLIER_SIGMAS = 5.0
"""A cell whose residual is beyond this many robust standard deviations is an outlier (a moved subject)."""
DARK_FLOOR = 0.25
OUTLIER_FLOOR = 0.03
"""Nor is one within this fraction of the local light of the fit (defocus and noise leave that much)."""
UNREGISTERED_RESIDUAL = 0.08
"""A fit whose median residual exceeds this fraction of the local light did not register the frame."""
UNREGISTERED_OUTLIERS = 0.5
"""Nor did one that had to leave out more than this fraction of the frame."""
PLAUSIBLE_GAIN = (0.7, 1.4)
"""Outside these times the metadata's light, a gain is implausible (another exposure, a flash, changing light)."""
LARGE_MOTION_PX = 3.0
POSE_FLOOR_PX, GAIN_FLOOR, CORNER_FLOOR = 0.05, 0.002, 0.01
"""What the fit measures to (bench.bracket_bench: shifts within 0.03 px, gains 0.05 %, corners 1 %): a correction
below these is left unapplied."""


@dataclass(frozen=True)
class FrameCalibration:
    """What :func:`calibrate_frame` found for one blurred frame, against the AIF.

    Attributes:
        name: the frame's file; f_number: its (marked) f-number.
        gain: per channel (R, G, B), the light the frame got over what its metadata's normalisation gave it.
        corner_illumination: the frame's illumination at the image corners over the AIF's (the centre's is 1).
        vignetting: the field's coefficients b_k of ρ^(2k) (module docstring).
        pose: an AIF pixel's position in this frame.
        residual: the fit's median |residual| over the local light (at least DARK_FLOOR of the mean).
        outliers: [H, W] bool, pixels the fit could not explain; None where there are none.
        registered: False where the frame could not be registered (``reason`` says why).
    """

    name: str
    f_number: float
    gain: tuple[float, float, float]
    corner_illumination: float
    vignetting: tuple[float, ...]
    pose: Similarity
    residual: float
    outlier_fraction: float = 0.0
    outliers: np.ndarray | None = field(default=None, repr=False, compare=False)
    registered: bool = True
    reason: str | None = None

    def illumination(self, shape: tuple[int, int]) -> np.ndarray:
        """[H, W]: the relative illumination field at every pixel."""
        rho2 = _rho_squared(shape, np.arange(shape[0]), np.arange(shape[1]))
        return 1.0 + sum(b * rho2 ** (k + 1) for k, b in enumerate(self.vignetting))

    def applied(self, shape: tuple[int, int]) -> dict[str, bool]:
        """Which corrections move the frame beyond the fit's own precision (a correction within it would only add
        its error): a pose that moves some pixel of ``shape`` by POSE_FLOOR_PX, a gain GAIN_FLOOR from 1, corners
        CORNER_FLOOR from the AIF's."""
        return {
            "pose": self.pose.largest_motion_px(shape) > POSE_FLOOR_PX,
            "gain": max(abs(g - 1.0) for g in self.gain) > GAIN_FLOOR,
            "vignetting": abs(self.corner_illumination - 1.0) > CORNER_FLOOR,
        }

    def to_json(self, shape: tuple[int, int]) -> dict[str, Any]:
        """solve.json's document for frames of ``shape`` (:func:`defocus_common.results.calibration_line` says it
        in words)."""
        s = self.pose
        return {
            "applied": self.applied(shape),
            "file": self.name, "f_number": self.f_number, "gain": list(self.gain),
            "corner_illumination": self.corner_illumination, "vignetting": list(self.vignetting),
            "shift_px": list(s.shift_px), "rotation_deg": s.rotation_deg, "scale": s.scale,
            "residual": self.residual if math.isfinite(self.residual) else None,
            "outlier_fraction": self.outlier_fraction, "registered": self.registered,
            "reason": self.reason,
        }  # fmt: skip

    def warnings(self, aif_f_number: float, shape: tuple[int, int]) -> list[str]:
        """Plain warnings where what was found is implausible: a large motion, a gain far from the metadata's."""
        if not self.registered:
            return [f"f/{self.f_number:g} was left out: {self.reason}"]
        out = []
        motion = self.pose.largest_motion_px(shape)
        if motion > LARGE_MOTION_PX:
            out.append(
                f"f/{self.f_number:g} sits up to {motion:.1f} px from f/{aif_f_number:g}: the camera moved between "
                f"f/{aif_f_number:g} and f/{self.f_number:g} (a tripod settling, the body touched); the solve moved "
                "it back, but a steadier rig gives better depth"
            )
        lo, hi = PLAUSIBLE_GAIN
        for channel, gain in zip("RGB", self.gain, strict=True):
            if not lo <= gain <= hi:
                out.append(
                    f"f/{self.f_number:g} got {gain:.2f}× the light its metadata says in {channel}: the exposure "
                    "settings in its file are not the ones it was taken with, or the light changed between frames"
                )
                break
        return out


def too_small_to_calibrate(shape: tuple[int, int], max_coc_px: float) -> str | None:
    """Why frames of ``shape`` (H, W) cannot be calibrated at this widest CoC, or None: the low-pass must reach
    LOWPASS_PER_COC CoCs within a twelfth of the shorter side."""
    needed = LOWPASS_PER_COC * max_coc_px
    if needed <= min(shape) / 12.0:
        return None
    return (f"self-calibration was skipped: frames of {shape[1]}×{shape[0]} px are too small to low-pass beyond "
            f"the widest CoC ({max_coc_px:.1f} px; it needs {12 * needed:.0f} px on the shorter side), so the "
            "metadata's exposure and a still camera were assumed")  # fmt: skip


def lowpass_sigma_px(max_coc_px: float, shape: tuple[int, int]) -> float:
    """The low-pass σ (px) for a bracket whose widest CoC is ``max_coc_px``: LOWPASS_PER_COC times it, at least
    LOWPASS_MIN_PX, at most a twelfth of the shorter side."""
    return float(min(max(LOWPASS_PER_COC * max_coc_px, LOWPASS_MIN_PX), min(shape) / 12.0))


def calibrate_frame(
    aif: np.ndarray, frame: np.ndarray, max_coc_px: float, *, name: str = "", f_number: float = 0.0
) -> FrameCalibration:
    """Measure ``frame``'s gain, vignetting and pose against ``aif`` (both [H, W, 3], linear, energy-normalised by
    their metadata) from their low-passed images (:func:`lowpass_sigma_px` of ``max_coc_px``, the widest CoC the
    depth range allows in either): a fit on coarse cells from the phase correlation's shift, then a few steps on
    fine ones (the coarse cells alias a little of what the low-pass keeps)."""
    h, w = aif.shape[:2]
    sigma_px = lowpass_sigma_px(max_coc_px, (h, w))
    p = np.zeros(7 + VIGNETTING_TERMS)
    p[:2] = _phase_shift(_cell_size(sigma_px, CELLS_PER_SIGMA, COARSE_CELLS, (h, w)), aif, frame)
    usable = _usable(aif, frame, max_coc_px, p[:2])
    coarse = _Level(aif, frame, usable, sigma_px, CELLS_PER_SIGMA, COARSE_CELLS)
    p[4:7] = coarse.gain_guess()
    p = coarse.fit(p, ITERATIONS)
    fine = _Level(aif, frame, usable, sigma_px, FINE_CELLS_PER_SIGMA, FINE_CELLS)
    if fine.q < coarse.q:
        p = fine.fit(p, FINE_ITERATIONS)
    if abs(math.expm1(p[3])) * math.hypot(h, w) / 2.0 < SCALE_FLOOR_PX:  # resampled as 1: no pixel moves by it
        p[3] = 0.0
    r, counts, _ = fine.residual(p)
    # over the local light, but never less than a quarter of the mean: a dark corner's few % are not a subject
    relative = np.abs(r) / np.maximum(fine.a_terms[0] / fine.scale, DARK_FLOOR)
    spread = _robust_sigma(relative[counts])
    bad_cells = (relative > max(OUTLIER_SIGMAS * spread, OUTLIER_FLOOR)).any(-1) & counts
    outlier_fraction = float(bad_cells.sum()) / max(int(counts.sum()), 1)
    median_residual = float(np.median(relative[counts])) if counts.any() else math.inf
    outliers = None
    if bad_cells.any():
        q = fine.q
        outliers = np.kron(ndimage.binary_dilation(bad_cells, iterations=1), np.ones((q, q), dtype=bool))
        outliers = np.pad(outliers, ((0, h - outliers.shape[0]), (0, w - outliers.shape[1])), mode="edge")
    p = _refine_by_phase(aif, frame, p, max_coc_px, outliers)
    pose = Similarity((float(p[0]), float(p[1])), math.degrees(p[2]), math.exp(p[3]))
    vignetting = tuple(float(b) for b in p[7:])
    reason = None
    if not math.isfinite(median_residual) or median_residual > UNREGISTERED_RESIDUAL:
        reason = (f"it does not match the AIF (the best alignment leaves {100 * median_residual:.0f} % of the light "
                  "unexplained): another scene, or the camera or the subject moved too much")  # fmt: skip
    elif outlier_fraction > UNREGISTERED_OUTLIERS:
        reason = f"{outlier_fraction:.0%} of it does not match the AIF: the subject or the light changed"
    return FrameCalibration(
        name, f_number, tuple(float(math.exp(g)) for g in p[4:7]), 1.0 + sum(vignetting), vignetting, pose,
        median_residual, outlier_fraction, outliers, reason is None, reason,
    )  # fmt: skip


class _Level:
    """The fit on cells of q×q pixels: the low-passed AIF (times each power of ρ², since the field multiplies the
    frame before the low-pass does), the frame's low-pass as splines, and the residual with its Jacobian."""

    def __init__(
        self, aif: np.ndarray, frame: np.ndarray, usable: tuple[np.ndarray, np.ndarray], sigma_px: float,
        cells_per_sigma: float, most_cells: int,
    ) -> None:  # fmt: skip
        h, w = self.shape = aif.shape[:2]
        q = self.q = _cell_size(sigma_px, cells_per_sigma, most_cells, (h, w))
        sigma = sigma_px / q
        rho2 = _rho_squared((h, w), np.arange(h), np.arange(w))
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

    def fit(self, p: np.ndarray, iterations: int) -> np.ndarray:
        """Robust (Cauchy-weighted) Levenberg–Marquardt steps from ``p``."""
        damping = 1e-3
        for _ in range(iterations):
            r, counts, jac = self.residual(p, jacobian=True)
            rv, jv = r[counts].reshape(-1), jac[counts].reshape(-1, p.size)
            weights = 1.0 / (1.0 + (rv / (2.0 * _robust_sigma(rv))) ** 2)  # a moved subject pulls little
            jw = jv * weights[:, None]
            normal, rhs = jw.T @ jv, -(jw.T @ rv)
            current = float((weights * rv * rv).sum())
            while True:
                step = np.linalg.solve(normal + damping * np.diag(np.diag(normal)), rhs)
                rt, counts_t, _ = self.residual(p + step)
                kept = (counts_t[counts][:, None] & np.ones(3, dtype=bool)).reshape(-1)
                if float((weights * rt[counts].reshape(-1) ** 2)[kept].sum()) <= current or damping > 1e6:
                    break
                damping *= 10.0
            p, damping = p + step, max(damping / 10.0, 1e-7)
            if np.abs(step[:2]).max() < 1e-4 and abs(step[2]) < 1e-7 and np.abs(step[3:]).max() < 1e-6:
                break
        return p


def corrected_frame(frame: np.ndarray, calibration: FrameCalibration) -> np.ndarray:
    """``frame`` [H, W, 3] on the AIF's pixels, with its gain and vignetting divided out (float32): each of the
    three where it exceeds what the fit can tell from none (:meth:`FrameCalibration.applied`)."""
    applied = calibration.applied(frame.shape[:2])
    out = sample(frame, calibration.pose) if applied["pose"] else np.asarray(frame, dtype=np.float64)
    if applied["vignetting"]:
        out = out / calibration.illumination(frame.shape[:2])[..., None]
    if applied["gain"]:
        out = out / np.asarray(calibration.gain)
    return out.astype(np.float32)


def _rho_squared(shape: tuple[int, int], rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """[len(rows), len(cols)]: (distance from the image centre over the corner's)² at those pixel coordinates."""
    h, w = shape
    cy, cx = (h - 1) / 2.0, (w - 1) / 2.0
    corner2 = cx * cx + cy * cy
    x, y = np.asarray(cols, np.float64)[None] - cx, np.asarray(rows, np.float64)[:, None] - cy
    return (x * x + y * y) / corner2


def _cell_size(sigma_px: float, cells_per_sigma: float, most_cells: int, shape: tuple[int, int]) -> int:
    """The side (px) of a level's cells: about σ / ``cells_per_sigma``, large enough for at most ``most_cells``."""
    return max(1, int(sigma_px / cells_per_sigma), math.ceil(math.sqrt(shape[0] * shape[1] / most_cells)))


def _usable(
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
    h, w, c = image.shape
    h, w = h - h % q, w - w % q
    return np.asarray(image[:h, :w], dtype=np.float64).reshape(h // q, q, w // q, q, c).mean(axis=(1, 3))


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


def _phase_shift(q: int, aif: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """The translation (x, y) in pixels that carries the AIF onto the frame: OpenCV's phase correlation of their
    luminance averaged over q×q cells, Hann-windowed."""
    a, b = _cells(aif, q).mean(-1), _cells(frame, q).mean(-1)
    window = cv2.createHanningWindow(a.shape[::-1], cv2.CV_64F)
    (dx, dy), _ = cv2.phaseCorrelate(a, b, window)
    return np.array([dx, dy]) * q


def _refine_by_phase(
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
    field_ = 1.0 + sum(b * _rho_squared((h, w), np.arange(h), np.arange(w)) ** (k + 1) for k, b in enumerate(p[7:]))
    luminance = frame.mean(-1)
    turned = abs(p[2]) * math.hypot(w, h) / 2.0 > PHASE_ROLL_PX
    if turned:  # turned back first (exactly), so that what is left is nearly a shift everywhere
        luminance = sample(luminance[..., None], Similarity((0.0, 0.0), math.degrees(p[2])))[..., 0]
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


def _robust_sigma(values: np.ndarray) -> float:
    """1.4826 × the median absolute deviation, never 0."""
    if values.size == 0:
        return 1.0
    return max(float(1.4826 * np.median(np.abs(values - np.median(values)))), 1e-9)


@dataclass(frozen=True)
class BracketCalibration:
    """Every selected blurred frame's calibration, in order, with the frames as the solve should read them."""

    calibrations: tuple[FrameCalibration, ...]
    images: tuple[np.ndarray | None, ...]
    """Each frame corrected onto the AIF (:func:`corrected_frame`); None for a frame left out."""
    warnings: tuple[str, ...]

    def outliers(self) -> np.ndarray | None:
        """[H, W] bool: where any frame kept differs from the AIF beyond what the fit explains; None if nowhere."""
        masks = [c.outliers for c in self.calibrations if c.registered and c.outliers is not None]
        return np.logical_or.reduce(masks) if masks else None


def calibrate_bracket(
    aif: np.ndarray, frames: list[tuple[str, float, np.ndarray]], max_coc_px: float, aif_f_number: float
) -> BracketCalibration:
    """Calibrate each of ``frames`` ((file, f-number, [H, W, 3] image)) against ``aif``; InputError in one line
    when none can be registered."""

    def one(frame: tuple[str, float, np.ndarray]) -> tuple[FrameCalibration, np.ndarray | None]:
        name, f_number, image = frame
        calibration = calibrate_frame(aif, image, max_coc_px, name=name, f_number=f_number)
        return calibration, corrected_frame(image, calibration) if calibration.registered else None

    # the frames are independent, and NumPy's FFTs and SciPy's interpolation release the GIL
    with ThreadPoolExecutor(max_workers=max(1, min(len(frames), os.cpu_count() or 1))) as pool:
        done = list(pool.map(one, frames))
    calibrations = [c for c, _ in done]
    images = [image for _, image in done]
    warnings = [w for c in calibrations for w in c.warnings(aif_f_number, aif.shape[:2])]
    if not any(c.registered for c in calibrations):
        why = "; ".join(f"f/{c.f_number:g}: {c.reason}" for c in calibrations)
        raise InputError(f"no blurred frame could be registered to the AIF f/{aif_f_number:g}, so the solve was "
                         f"refused: {why}")  # fmt: skip
    return BracketCalibration(tuple(calibrations), tuple(images), tuple(warnings))
