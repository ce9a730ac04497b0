"""Checks of outside values that name the field and the bound it broke, raising the caller's error class.

Every document the project reads — scene.json (:mod:`defocus_common.scene`), rig.toml (:mod:`capture_agent.rig`),
the rig calibration (:mod:`defocus_common.calibration`), the ChArUco board (:mod:`calib.board`) — and every solve
option (:class:`defocus_common.solve_options.Spec`) is checked with these, so that one rule reads the same
everywhere: ``WHERE must be a number in (0, 2000), got -1``.
"""

from __future__ import annotations

import math
from numbers import Real
from typing import Any

from defocus_common.errors import InputError

ErrorClass = type[Exception]


def bounds_text(
    minimum: float | None = None, maximum: float | None = None, *, open_min: bool = False, open_max: bool = False
) -> str:
    """The bounds in words: ``in (0, 2000)``, ``in [1, 10000]``, ``> 0``, ``≥ 1``, ``≤ 5``; empty without bounds."""
    if minimum is not None and maximum is not None:
        return f"in {'(' if open_min else '['}{minimum:g}, {maximum:g}{')' if open_max else ']'}"
    if minimum is not None:
        return f"{'>' if open_min else '≥'} {minimum:g}"
    if maximum is not None:
        return f"{'<' if open_max else '≤'} {maximum:g}"
    return ""


def number(
    value: Any,
    where: str,
    error: ErrorClass = InputError,
    *,
    minimum: float | None = None,
    maximum: float | None = None,
    open_min: bool = False,
    open_max: bool = False,
    integer: bool = False,
    unit: str = "",
) -> Any:
    """``value`` as a float (an int with ``integer``), or ``error``: "``where`` must be a number in (0, 1) m, got …".

    A bool is not a number; NaN and infinities never pass (a number bounded on one side only reads "a finite number
    > 0")."""
    bounds = bounds_text(minimum, maximum, open_min=open_min, open_max=open_max)
    if integer:
        noun = "an integer"
    else:
        noun = "a number" if minimum is not None and maximum is not None else "a finite number"
    what = " ".join(part for part in (noun, bounds, unit) if part)
    kinds = (int,) if integer else (int, float)
    fits = not isinstance(value, bool) and isinstance(value, kinds) and math.isfinite(value)
    if fits and minimum is not None:
        fits = value > minimum if open_min else value >= minimum
    if fits and maximum is not None:
        fits = value < maximum if open_max else value <= maximum
    if not fits:
        raise error(f"{where} must be {what}, got {value!r}")
    return int(value) if integer else float(value)


def positive_finite(name: str, value: object) -> float:
    """``value`` as a float, or InputError naming ``name`` where it is not finite and > 0 (TypeError where it is not a
    real number at all: a bug in the caller, not a value out of range)."""
    if isinstance(value, bool) or not isinstance(value, Real):
        raise TypeError(f"{name} must be a real number, got {type(value).__name__}")
    return number(float(value), name, minimum=0.0, open_min=True)


def boolean(value: Any, where: str, error: ErrorClass = InputError) -> bool:
    """``value``, or ``error`` where it is not true or false."""
    if not isinstance(value, bool):
        raise error(f"{where} must be true or false, got {value!r}")
    return value


def string(value: Any, where: str, error: ErrorClass = InputError) -> str:
    """``value``, or ``error`` where it is not a string."""
    if not isinstance(value, str):
        raise error(f"{where} must be a string, got {value!r}")
    return value


def mapping(value: Any, where: str, error: ErrorClass = InputError) -> dict[str, Any]:
    """``value``, or ``error`` where it is not an object (a dict)."""
    if not isinstance(value, dict):
        raise error(f"{where} must be an object, got {type(value).__name__}")
    return value


def required(doc: dict[str, Any], key: str, where: str, error: ErrorClass = InputError) -> Any:
    """``doc[key]``, or ``error`` saying that ``where`` + ``key`` is missing."""
    if key not in doc:
        raise error(f"{where}{key} is missing")
    return doc[key]
