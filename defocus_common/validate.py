"""Argument checks that name the field and the bound it broke."""

from __future__ import annotations

import math
from numbers import Real

from defocus_common.errors import InputError


def positive_finite(name: str, value: object) -> float:
    """Return ``value`` as a float, or raise ValueError naming ``name`` if it is not finite and > 0."""
    if isinstance(value, bool) or not isinstance(value, Real):
        raise TypeError(f"{name} must be a real number, got {type(value).__name__}")
    number = float(value)
    if not math.isfinite(number) or number <= 0.0:
        raise InputError(f"{name} must be finite and > 0, got {value!r}")
    return number
