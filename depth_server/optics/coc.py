"""Circle of confusion of a thin lens, differentiable in depth."""

from __future__ import annotations

from typing import TypeVar

import numpy as np
import torch

from defocus_common.lens import ThinLens

Depths = TypeVar("Depths", torch.Tensor, np.ndarray)


def coc_diameter_px(depth_m: Depths, lens: ThinLens) -> Depths:
    """CoC diameter in pixels, c(d) = f²/N · |d − F| / (d (F − f) s), elementwise.

    Args:
        depth_m: depth in metres, any shape, > 0: a tensor, or a NumPy array (the scorer's few depths at a time).
        lens: focal length f, focus distance F, f-number N and pixel pitch s.

    Returns:
        ``depth_m``'s kind, shape and dtype; zero at the focus distance, growing on either side.
    """
    return lens.coc_scale_px * abs(depth_m - lens.focus_distance_m) / depth_m


def coc_ddepth_px_per_m(depth_m: torch.Tensor, lens: ThinLens) -> torch.Tensor:
    """∂c/∂d in pixels per metre: f²/(N (F − f) s) · sign(d − F) · F / d² (0 at the focus distance)."""
    return (
        (lens.coc_scale_px * lens.focus_distance_m) * torch.sign(depth_m - lens.focus_distance_m) / (depth_m * depth_m)
    )
