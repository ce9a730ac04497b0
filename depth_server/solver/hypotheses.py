"""Inverse-depth hypotheses of the cost volume: where the kernels are smooth in 1/d, and how 1/d maps to depth.

The CoC is linear in u = 1/d. Every kink of the PSF (a CoC at which a ring of pixels starts or stops gaining
weight, :meth:`RadialPSF.kinks_px`) for any lens is a hypothesis; between two kinks the hypotheses are evenly
spaced, so that within a piece each kernel is smooth in u (for the disc, linear in c).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from defocus_common.errors import InputError
from defocus_common.lens import ThinLens
from depth_server.optics.coc import coc_diameter_px
from depth_server.optics.psf import RadialPSF

FAR_LIMIT_M = 60.0  # the depth written for "at infinity": beyond it the CoC moves by < F/60 of its range
MAX_HYPOTHESES = 256
KINK_LIMIT_PX = 8.0  # kinks of kernels up to this CoC are hypotheses; beyond, a kink moves a kernel little


@dataclass(frozen=True)
class Hypotheses:
    """inverse_depth: [K] in 1/m, float64, ascending. breaks: the indices of the hypotheses that start a piece
    (0 and every kink): between two breaks the hypotheses are evenly spaced, at least three to a piece."""

    inverse_depth: torch.Tensor
    breaks: frozenset[int]
    step_px: float = 0.25
    """The CoC step between hypotheses actually taken, px."""

    def __len__(self) -> int:
        return len(self.inverse_depth)


SIDES = ("far", "near", "both")
"""Which side of the focus distance the hypotheses cover: ``both`` once a frame focused elsewhere tells them apart."""


def resolved_side(side: str, stepped: bool) -> str:
    """The hypotheses' side for the option ``side``: "auto" is both sides where a focus-stepped frame tells them
    apart (``stepped``), else the far side."""
    return ("both" if stepped else "far") if side == "auto" else side


def depth_bounds_m(focus_m: float, side: str, near_m: float | None, far_m: float | None) -> tuple[float, float]:
    """The depths (m) the cost volume covers: from the focus distance to infinity on the far side, from a third of
    it to it on the near side, both of those for ``both``, narrowed to the user's bounds; InputError where they hold
    nothing on that side."""
    if side not in SIDES:
        raise InputError(f"side must be one of {SIDES}, got {side!r}")
    if side == "both":
        lo_d = near_m if near_m is not None else focus_m / 3.0
        hi_d = math.inf if far_m is None else far_m
        if hi_d <= lo_d:
            raise InputError(f"the depth range [{near_m}, {far_m}] m is empty")
    elif side == "far":
        lo_d = focus_m if near_m is None else max(near_m, focus_m)
        hi_d = math.inf if far_m is None else far_m
        if hi_d <= lo_d:
            raise InputError(
                f"the depth range [{near_m}, {far_m}] m holds nothing beyond the focus distance {focus_m} m"
            )
    else:
        hi_d = focus_m if far_m is None else min(far_m, focus_m)
        lo_d = near_m if near_m is not None else focus_m / 3.0
        if hi_d <= lo_d:
            raise InputError(
                f"the depth range [{near_m}, {far_m}] m holds nothing before the focus distance {focus_m} m"
            )
    return lo_d, hi_d


def coc_slope_px(lenses: Sequence[ThinLens]) -> float:
    """|dc/du| = k·F of the lens whose CoC moves fastest with the inverse depth u, px·m."""
    return max(lens.coc_scale_px * lens.focus_distance_m for lens in lenses)


def widest_coc_px(lenses: Sequence[ThinLens], side: str, near_m: float | None, far_m: float | None) -> float:
    """The widest CoC diameter (px) any of ``lenses`` gives a depth within :func:`depth_bounds_m`."""
    lo_d, hi_d = depth_bounds_m(lenses[0].focus_distance_m, side, near_m, far_m)
    return max(lens.coc_scale_px * abs(1.0 - lens.focus_distance_m / d) for lens in lenses for d in (lo_d, hi_d))


def inverse_depth_hypotheses(
    lenses: Sequence[ThinLens],
    side: str,
    near_m: float | None,
    far_m: float | None,
    step_px: float = 0.25,
    psf: RadialPSF | None = None,
) -> Hypotheses:
    """Inverse depths between the focus distance and infinity on the far side (or the user's bounds), between
    the bounds and the focus distance on the near side, over both for ``both``.

    Each lens's own focus distance (a frame focused elsewhere has its zero of blur elsewhere) and every kink of
    ``psf`` (:meth:`RadialPSF.kinks_px`, up to KINK_LIMIT_PX) for any of ``lenses`` (every kernel the residual
    uses, ``lenses[0]`` one of the bracket) is a hypothesis, so that between two breaks each kernel is smooth in
    1/d; in between,
    hypotheses are evenly spaced so that no lens's CoC moves by more than ``step_px`` from one to the next, two
    steps at least — ``step_px`` grown by quarters where that would take more than MAX_HYPOTHESES."""
    lo_d, hi_d = depth_bounds_m(lenses[0].focus_distance_m, side, near_m, far_m)
    u_hi, u_lo = 1.0 / lo_d, (0.0 if math.isinf(hi_d) else 1.0 / hi_d)
    edges = {u_lo, u_hi}
    for lens in lenses:
        k, at = lens.coc_scale_px, lens.focus_distance_m
        candidates = [1.0 / at]  # where its CoC is zero: the kink of |1 − F·u|
        if psf is not None:
            for c in psf.kinks_px(min(max(k * abs(1.0 - at * u) for u in (u_lo, u_hi)), KINK_LIMIT_PX)):
                candidates += [(1.0 - c / k) / at, (1.0 + c / k) / at]
        edges.update(u for u in candidates if u_lo < u < u_hi)
    ordered = sorted(edges)
    scale = coc_slope_px(lenses)

    def split(step: float) -> list[int]:
        return [max(math.ceil((b - a) * scale / step), 2) for a, b in itertools.pairwise(ordered)]

    steps = split(step_px)
    while sum(steps) + 1 > MAX_HYPOTHESES and 2 * len(steps) + 1 <= MAX_HYPOTHESES:
        step_px *= 1.25  # wide CoCs: coarser between kinks (the interpolation there is exact for the disc)
        steps = split(step_px)
    if sum(steps) + 1 > MAX_HYPOTHESES:
        raise InputError(
            f"the depth range holds {len(steps) - 1} kinks of the PSF, more than {MAX_HYPOTHESES // 2 - 1} hypotheses "
            "can follow: narrow it (dfd_near_m, dfd_far_m) or solve at a lower resolution"
        )
    while sum(steps) < 15:  # at least 16 hypotheses: split the widest steps further
        widest = max(range(len(steps)), key=lambda n: (ordered[n + 1] - ordered[n]) / steps[n])
        steps[widest] += 1
    pieces = [
        torch.linspace(a, b, n + 1, dtype=torch.float64)[:-1]
        for (a, b), n in zip(itertools.pairwise(ordered), steps, strict=True)
    ]
    starts = itertools.accumulate(steps[:-1], initial=0)
    inverse = torch.cat([*pieces, torch.tensor([u_hi], dtype=torch.float64)])
    return Hypotheses(inverse, frozenset(starts), step_px)


def depth_of_inverse(inverse: torch.Tensor) -> torch.Tensor:
    """Depth (m) of the inverse depths ``inverse`` (1/m), 0 taken as 10·FAR_LIMIT_M."""
    return 1.0 / inverse.clamp_min(1.0 / (10 * FAR_LIMIT_M))


def coc_at_inverse(lens: ThinLens | None, inverse: torch.Tensor) -> torch.Tensor:
    """CoC diameters (px) of ``lens`` at the inverse depths ``inverse``; zeros for a pinhole (None)."""
    return coc_diameter_px(depth_of_inverse(inverse), lens) if lens is not None else torch.zeros_like(inverse)
