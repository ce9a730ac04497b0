"""Depth metrics as defined by ZoeDepth (and used by the paper), on pixels valid in both maps."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from defocus_common.errors import InputError


@dataclass(frozen=True)
class DepthMetrics:
    """AbsRel, RMSE (m), log10 and δ1–δ3 over ``valid_pixels`` pixels."""

    abs_rel: float
    rmse_m: float
    log10: float
    delta1: float
    delta2: float
    delta3: float
    valid_pixels: int

    def to_json(self) -> dict[str, float | int]:
        return asdict(self)


def valid_mask(pred_m: np.ndarray, gt_m: np.ndarray, min_depth_m: float, max_depth_m: float) -> np.ndarray:
    """Pixels where both maps are finite and > 0 and the reference lies in [min_depth_m, max_depth_m]."""
    return (
        np.isfinite(pred_m)
        & np.isfinite(gt_m)
        & (pred_m > 0)
        & (gt_m > 0)
        & (gt_m >= min_depth_m)
        & (gt_m <= max_depth_m)
    )


def depth_metrics(
    pred_m: np.ndarray, gt_m: np.ndarray, *, min_depth_m: float = 1e-3, max_depth_m: float = math.inf
) -> DepthMetrics:
    """Compare predicted depth ``pred_m`` with reference ``gt_m`` (same shape, metres; 0 = invalid).

    AbsRel = mean |d − d̂| / d; RMSE = sqrt(mean (d − d̂)²); log10 = mean |log10 d − log10 d̂|;
    δn = fraction with max(d/d̂, d̂/d) < 1.25ⁿ. d is the reference, d̂ the prediction. Neither map is
    clipped: pixels outside the valid range are left out, never altered.
    """
    pred = np.asarray(pred_m, dtype=np.float64)
    gt = np.asarray(gt_m, dtype=np.float64)
    if pred.shape != gt.shape:
        raise InputError(f"pred_m and gt_m must have the same shape, got {pred.shape} and {gt.shape}")
    if not (0 <= min_depth_m < max_depth_m):
        raise InputError(f"need 0 ≤ min_depth_m < max_depth_m, got {min_depth_m} and {max_depth_m}")
    mask = valid_mask(pred, gt, min_depth_m, max_depth_m)
    count = int(mask.sum())
    if count == 0:
        raise InputError("no pixel is valid in both depth maps within the valid range")
    d, p = gt[mask], pred[mask]
    ratio = np.maximum(d / p, p / d)
    return DepthMetrics(
        abs_rel=float(np.mean(np.abs(d - p) / d)),
        rmse_m=float(np.sqrt(np.mean((d - p) ** 2))),
        log10=float(np.mean(np.abs(np.log10(d) - np.log10(p)))),
        delta1=float(np.mean(ratio < 1.25)),
        delta2=float(np.mean(ratio < 1.25**2)),
        delta3=float(np.mean(ratio < 1.25**3)),
        valid_pixels=count,
    )
