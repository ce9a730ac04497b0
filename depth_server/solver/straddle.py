"""Does a one-sided solve's scene straddle its focus distance? An aperture bracket cannot tell a point in front of
the focus plane from one behind it, so a solve without a focus-stepped frame takes one side (``--side far`` by
default) and folds whatever lies on the other onto it. Where a surface crosses the focus plane, the fold leaves a
trace in the solve's own depth: textured pixels in focus (the widest frame's CoC near zero, and that frame as sharp
there as the AIF) with blurred pixels on both sides of them, one side the folded one. A scene focused in front of
its nearest object has none in focus; one focused on a flat nearest object has them at an edge of the blurred
region, not between blurred pixels.

Evidence, not proof: a scene that jumps across the focus plane (a step from in front of it to behind it) has no
pixel in focus and goes unseen, and a subject focused on in front of a blurred background is reported, rightly, as
its own front half lies before the focus plane.
"""

from __future__ import annotations

from collections.abc import Sequence

import kornia
import torch

from depth_server.optics.coc import coc_diameter_px
from depth_server.solver.filters import quantile
from depth_server.solver.frames import BlurredFrame

IN_FOCUS_PX = 1.75
"""A pixel is in focus where the widest frame's CoC is below this (a disc under two pixels is hard to tell from
a delta, and the solve's depth settles anywhere there)."""
BLURRED_PX = 3.0
"""A pixel is blurred where that CoC is at least this."""
TEXTURED = 0.1
"""The AIF's local gradient energy (relative to its 95th percentile) a pixel needs to count: where the scene has no
texture, blur says nothing of depth. (The cost curve's own confidence will not do: it is low inside the depth of
field, where every CoC under a pixel looks alike.)"""
TEXTURE_PX = 7
"""The box the gradient energy is averaged over."""
SHARP = 0.5
"""... and an in-focus pixel must be one the widest frame kept sharp: its gradient energy at least this share of
the AIF's. The solve's depth alone will not do: where every frame is blurred far beyond what the frame size can
tell (a CoC of tens of pixels), the cost curve flattens and its minimum can fall at the focus distance."""
MIN_SHARE = 0.05
"""The warning is given where at least this share of the textured pixels is in focus with blurred pixels on both
sides of it (left and right in its row, or above and below in its column)."""


def texture(aif: torch.Tensor) -> torch.Tensor:
    """[1, 1, H, W]: the AIF's luminance gradient energy, box-averaged over :data:`TEXTURE_PX`."""
    luminance = aif.float().mean(dim=1, keepdim=True)
    gradient = kornia.filters.spatial_gradient(luminance)  # [1, 1, 2, H, W]
    return kornia.filters.box_blur(gradient.square().sum(dim=2), (TEXTURE_PX, TEXTURE_PX))


def _both_sides(blurred: torch.Tensor, dim: int) -> torch.Tensor:
    """[H, W] bool: a blurred pixel before each pixel along ``dim`` (its row for 1, its column for 0), and one after."""
    through = blurred.int().cumsum(dim)
    return (through - blurred.int() > 0) & (through < through.narrow(dim, blurred.shape[dim] - 1, 1))


def straddle_warning(depth_m: torch.Tensor, aif: torch.Tensor, frames: Sequence[BlurredFrame], side: str) -> str | None:
    """A warning where ``depth_m`` ([1, 1, H, W], metres, solved on ``side`` "far" or "near") shows the scene
    probably straddles the focus distance, else None. ``aif`` [1, C, H, W]: the all-in-focus frame (where it has
    texture, the depth counts); ``frames``: the bracket's blurred frames."""
    widest = max(frames, key=lambda frame: frame.lens.coc_scale_px)
    coc = coc_diameter_px(depth_m, widest.lens)[0, 0]
    cues = texture(aif)[0, 0]
    counted = cues >= TEXTURED * quantile(cues, 0.95).clamp_min(1e-12)
    sharp = texture(widest.image)[0, 0] >= SHARP * cues
    in_focus, blurred = counted & sharp & (coc < IN_FOCUS_PX), counted & (coc >= BLURRED_PX)
    total = int(counted.sum())
    between = in_focus & (_both_sides(blurred, 0) | _both_sides(blurred, 1))
    share = float(between.sum()) / max(total, 1)
    if share < MIN_SHARE:
        return None
    other = "near" if side == "far" else "far"
    focus = widest.lens.focus_distance_m
    return (
        f"the scene probably straddles the focus distance {focus:g} m: {share:.0%} of its textured pixels are in "
        "focus between blurred ones. An aperture bracket alone cannot tell the sides "
        f"apart, so whatever lies on the {other} side came out folded onto the {side} side. Add a focus-stepped frame "
        "(capture --focus-step near:2), or focus in front of the nearest object and shoot again"
    )
