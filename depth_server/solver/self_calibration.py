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
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import ndimage

from defocus_common.errors import InputError
from defocus_common.resample import Similarity, sample
from depth_server.solver.frame_fit import (
    CELLS_PER_SIGMA,
    COARSE_CELLS,
    FINE_CELLS,
    FINE_CELLS_PER_SIGMA,
    FINE_ITERATIONS,
    ITERATIONS,
    LOWPASS_PER_COC,
    SCALE_FLOOR_PX,
    VIGNETTING_TERMS,
    Level,
    cell_size,
    lowpass_sigma_px,
    phase_shift,
    refine_by_phase,
    rho_squared,
    robust_sigma,
    usable,
)  # fmt: skip
from depth_server.solver.frames import Stopped

OUTLIER_SIGMAS = 5.0
"""A cell whose residual is beyond this many robust standard deviations is an outlier (a moved subject)."""
DARK_FLOOR = 0.25
"""Residuals are measured over the local light, but never over less than this fraction of the mean light."""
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
        pose_uncertainty_px: how far apart the low-pass fit and the phase refinement put a corner: where the
            scene's defocus moves the frame's local mean, neither is exact, and a pose within it is not applied.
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
    pose_uncertainty_px: float = 0.0

    def illumination(self, shape: tuple[int, int]) -> np.ndarray:
        """[H, W]: the relative illumination field at every pixel."""
        rho2 = rho_squared(shape, np.arange(shape[0]), np.arange(shape[1]))
        return 1.0 + sum(b * rho2 ** (k + 1) for k, b in enumerate(self.vignetting))

    def applied(self, shape: tuple[int, int]) -> dict[str, bool]:
        """Which corrections move the frame beyond the fit's own precision (a correction within it would only add
        its error): a pose that moves some pixel of ``shape`` by POSE_FLOOR_PX plus twice its uncertainty, a gain
        GAIN_FLOOR from 1, corners CORNER_FLOOR from the AIF's."""
        return {
            "pose": self.pose.largest_motion_px(shape) > POSE_FLOOR_PX + 2.0 * self.pose_uncertainty_px,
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
            "pose_uncertainty_px": self.pose_uncertainty_px,
            "reason": self.reason,
        }  # fmt: skip

    def warnings(self, aif_f_number: float, shape: tuple[int, int]) -> list[str]:
        """Plain warnings where what was found is implausible: a large motion, a gain far from the metadata's."""
        if not self.registered:
            return [f"f/{self.f_number:g} was left out: {self.reason}"]
        out = []
        # the camera's motion: a frame after a focus step also breathes (its scale), which is not the camera's
        motion = Similarity(self.pose.shift_px, self.pose.rotation_deg).largest_motion_px(shape)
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


def calibrate_frame(
    aif: np.ndarray,
    frame: np.ndarray,
    max_coc_px: float,
    *,
    name: str = "",
    f_number: float = 0.0,
    free_scale: bool = False,
    should_stop: Callable[[], bool] | None = None,
) -> FrameCalibration:
    """Measure ``frame``'s gain, vignetting and pose against ``aif`` (both [H, W, 3], linear, energy-normalised by
    their metadata) from their low-passed images (:func:`lowpass_sigma_px` of ``max_coc_px``, the widest CoC the
    depth range allows in either): a fit on coarse cells from the phase correlation's shift, then a few steps on
    fine ones (the coarse cells alias a little of what the low-pass keeps). The scale is fitted only with
    ``free_scale`` (a frame focused elsewhere); a bracket at one focus distance shares its magnification.
    :class:`Stopped` where ``should_stop``, asked before each stage, says so."""

    def stage() -> None:
        _ask(should_stop, name or "a frame")

    h, w = aif.shape[:2]
    sigma_px = lowpass_sigma_px(max_coc_px, (h, w))
    p = np.zeros(7 + VIGNETTING_TERMS)
    p[:2] = phase_shift(cell_size(sigma_px, CELLS_PER_SIGMA, COARSE_CELLS, (h, w)), aif, frame)
    mask = usable(aif, frame, max_coc_px, p[:2])
    stage()
    coarse = Level(aif, frame, mask, sigma_px, CELLS_PER_SIGMA, COARSE_CELLS)
    p[4:7] = coarse.gain_guess()
    stage()
    p = coarse.fit(p, ITERATIONS, free_scale)
    stage()
    fine = Level(aif, frame, mask, sigma_px, FINE_CELLS_PER_SIGMA, FINE_CELLS)
    stage()
    if fine.q < coarse.q:
        p = fine.fit(p, FINE_ITERATIONS, free_scale)
    stage()
    if abs(math.expm1(p[3])) * math.hypot(h, w) / 2.0 < SCALE_FLOOR_PX:  # resampled as 1: no pixel moves by it
        p[3] = 0.0
    r, counts, _ = fine.residual(p)
    # over the local light, but never less than a quarter of the mean: a dark corner's few % are not a subject
    relative = np.abs(r) / np.maximum(fine.a_terms[0] / fine.scale, DARK_FLOOR)
    spread = robust_sigma(relative[counts])
    bad_cells = (relative > max(OUTLIER_SIGMAS * spread, OUTLIER_FLOOR)).any(-1) & counts
    outlier_fraction = float(bad_cells.sum()) / max(int(counts.sum()), 1)
    median_residual = float(np.median(relative[counts])) if counts.any() else math.inf
    outliers = None
    if bad_cells.any():
        q = fine.q
        outliers = np.kron(ndimage.binary_dilation(bad_cells, iterations=1), np.ones((q, q), dtype=bool))
        outliers = np.pad(outliers, ((0, h - outliers.shape[0]), (0, w - outliers.shape[1])), mode="edge")
    lowpass_pose = Similarity((float(p[0]), float(p[1])), math.degrees(p[2]), math.exp(p[3]))
    stage()
    p = refine_by_phase(aif, frame, p, max_coc_px, outliers)
    pose = Similarity((float(p[0]), float(p[1])), math.degrees(p[2]), math.exp(p[3]))
    # the two estimates see different frequencies: where the scene's defocus moves them apart, neither is exact
    uncertainty = pose.distance_px(lowpass_pose, (h, w))
    vignetting = tuple(float(b) for b in p[7:])
    reason = None
    if not math.isfinite(median_residual) or median_residual > UNREGISTERED_RESIDUAL:
        reason = (f"it does not match the AIF (the best alignment leaves {100 * median_residual:.0f} % of the light "
                  "unexplained): another scene, or the camera or the subject moved too much")  # fmt: skip
    elif outlier_fraction > UNREGISTERED_OUTLIERS:
        reason = f"{outlier_fraction:.0%} of it does not match the AIF: the subject or the light changed"
    return FrameCalibration(
        name, f_number, tuple(float(math.exp(g)) for g in p[4:7]), 1.0 + sum(vignetting), vignetting, pose,
        median_residual, outlier_fraction, outliers, reason is None, reason, uncertainty,
    )  # fmt: skip


def _ask(should_stop: Callable[[], bool] | None, name: str) -> None:
    """:class:`Stopped` where ``should_stop`` says so, while calibrating the frame ``name``."""
    if should_stop is not None and should_stop():
        raise Stopped(f"stopped while calibrating {name}")


def corrected_frame(frame: np.ndarray, calibration: FrameCalibration) -> np.ndarray:
    """``frame`` [H, W, 3] on the AIF's pixels, with its gain and vignetting divided out (float32): each of the
    three where it exceeds what the fit can tell from none (:meth:`FrameCalibration.applied`)."""
    applied = calibration.applied(frame.shape[:2])
    # float32 throughout: the resampling's transforms take half the time and memory (1.4–1.6 s against 3.1–3.8 s for
    # a 2808×1872 frame), within 1e-6 of the frame's peak of the float64 ones
    out = sample(frame, calibration.pose, np.float32) if applied["pose"] else np.array(frame, dtype=np.float32)
    if applied["vignetting"]:  # in place: a 20-megapixel frame's copies are 0.25 GB each
        out /= calibration.illumination(frame.shape[:2])[..., None]
    if applied["gain"]:
        out /= np.asarray(calibration.gain)
    return out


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
    aif: np.ndarray,
    frames: list[tuple[str, float, np.ndarray]],
    max_coc_px: float,
    aif_f_number: float,
    refocused: frozenset[str] = frozenset(),
    should_stop: Callable[[], bool] | None = None,
) -> BracketCalibration:
    """Calibrate each of ``frames`` ((file, f-number, [H, W, 3] image)) against ``aif``, the scale free for those
    named in ``refocused`` (taken after a focus step: they breathe); InputError in one line when none can be
    registered; :class:`Stopped` where ``should_stop``, asked before each stage of each frame, says so."""

    def one(frame: tuple[str, float, np.ndarray]) -> tuple[FrameCalibration, np.ndarray | None]:
        name, f_number, image = frame
        calibration = calibrate_frame(aif, image, max_coc_px, name=name, f_number=f_number,
                                      free_scale=name in refocused, should_stop=should_stop)  # fmt: skip
        _ask(should_stop, name)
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
