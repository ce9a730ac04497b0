"""Camera setting strings ↔ numbers: "f/5.6", "1/125", "0.0100s", "2.5", "30\"", "ISO 400", "Auto"."""

from __future__ import annotations

import math
import re
from collections.abc import Sequence

from defocus_common.errors import InputError

_NUMBER = r"(\d+(?:\.\d+)?)"


def parse_f_number(text: str) -> float | None:
    """'f/8', 'F8', '8', 'f/5.6' → 8.0, 5.6; None for anything else ('implicit auto', '')."""
    match = re.fullmatch(rf"\s*(?:[fF]\s*/?\s*)?{_NUMBER}\s*", text)
    return float(match.group(1)) if match else None


def parse_shutter_s(text: str) -> float | None:
    """'1/125', '0.0100s', '2.5', '30"', '1"3' (1.3 s) → seconds; None for 'bulb', 'auto' and the like."""
    t = text.strip().lower().removesuffix("s").strip()
    if match := re.fullmatch(rf"{_NUMBER}\s*/\s*{_NUMBER}", t):
        den = float(match.group(2))
        return float(match.group(1)) / den if den > 0 else None
    if match := re.fullmatch(r"(\d+)\"(\d+)", t):
        return float(f"{match.group(1)}.{match.group(2)}")
    if match := re.fullmatch(rf"{_NUMBER}\"?", t):
        value = float(match.group(1))
        return value if value > 0 else None
    return None


def parse_iso(text: str) -> float | None:
    """'100', 'ISO 400' → 100.0, 400.0; None for 'Auto'."""
    match = re.fullmatch(rf"\s*(?:iso\s*)?{_NUMBER}\s*", text.lower())
    return float(match.group(1)) if match else None


def nearest(value: float, available: Sequence[float]) -> float:
    """The available value closest to ``value`` in log scale (stops), ties to the longer/larger."""
    if not available:
        raise InputError("no values to choose from")
    return min(available, key=lambda v: (abs(math.log(v / value)), -v))
