"""Energy balance between frames of an aperture bracket (radiometrically linear data only)."""

from __future__ import annotations

import numpy as np

from defocus_common.errors import InputError
from defocus_common.validate import positive_finite


def energy_factor(exposure_s: float, f_number: float, ref_exposure_s: float, ref_f_number: float) -> float:
    """Factor that brings a frame to the reference (all-in-focus) exposure: (t_ref / t) · (N² / N_ref²).

    A frame taken with exposure time ``exposure_s`` at ``f_number`` collected t/N² as much light per
    pixel as the reference frame collected t_ref/N_ref²; multiplying it by this factor equalises them.
    """
    t = positive_finite("exposure_s", exposure_s)
    n = positive_finite("f_number", f_number)
    t_ref = positive_finite("ref_exposure_s", ref_exposure_s)
    n_ref = positive_finite("ref_f_number", ref_f_number)
    return (t_ref / t) * (n * n) / (n_ref * n_ref)


def energy_normalise(
    frame: np.ndarray, exposure_s: float, f_number: float, ref_exposure_s: float, ref_f_number: float
) -> np.ndarray:
    """Return a new float32 copy of a linear ``frame`` (any shape) scaled by :func:`energy_factor`.

    The input is never modified. Raises ValueError if the frame holds non-finite values.
    """
    factor = energy_factor(exposure_s, f_number, ref_exposure_s, ref_f_number)
    data = np.asarray(frame)
    if not np.issubdtype(data.dtype, np.number) or np.issubdtype(data.dtype, np.complexfloating):
        raise TypeError(f"frame must be a real numeric array, got dtype {data.dtype}")
    if not np.all(np.isfinite(data)):
        raise InputError("frame must hold only finite values")
    return data.astype(np.float32) * np.float32(factor)
