"""How far a solved depth can be trusted, per pixel: from the defocus residual and the CoC's sensitivity to depth
(:func:`confidence_map`), and whether blur can tell depth there at all (:func:`identifiable`)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F

from defocus_common.errors import InputError
from defocus_common.solve_options import SolveOptions
from depth_server.optics import coc_diameter_px
from depth_server.optics.coc import coc_ddepth_px_per_m
from depth_server.solver.filters import box_filter
from depth_server.solver.frames import BlurredFrame


def confidence_map(
    depth_m: torch.Tensor,
    frames: Sequence[BlurredFrame],
    residuals: Sequence[torch.Tensor],
    options: SolveOptions,
    window: int = 9,
) -> torch.Tensor:
    """Per-pixel confidence in [0, 1] from the local defocus residual and the depth sensitivity of the CoC.

    A depth error δ changes the blur by about ½·|∇x_b|·|∂c/∂d|·δ (intensity), so with R the local mean squared
    residual and E the local mean of (½·|∇x_b|·|∂c/∂d|)², σ_d = sqrt(R / E) is a depth uncertainty in metres;
    confidence = 1 / (1 + σ_d / confidence_ref_m). Low where the scene is textureless (E → 0), where the model
    does not fit (occlusions, motion) and where the CoC barely changes with depth. ``residuals`` are the forward
    model's (:class:`ForwardModel`) at ``depth_m``; the gradient is the observed blurred frame's.
    """
    if len(residuals) != len(frames):
        raise InputError(f"confidence_map needs one residual per frame, got {len(frames)} and {len(residuals)}")
    for k, (frame, r) in enumerate(zip(frames, residuals, strict=True)):
        if r.shape[-2:] != depth_m.shape[-2:] or frame.image.shape[-2:] != depth_m.shape[-2:]:
            raise InputError(f"confidence_map: frames[{k}] and its residual must be {tuple(depth_m.shape[-2:])} like "
                             f"depth_m, got {tuple(frame.image.shape[-2:])} and {tuple(r.shape[-2:])}")  # fmt: skip
    residual = torch.zeros_like(depth_m)
    signal = torch.zeros_like(depth_m)
    for frame, r in zip(frames, residuals, strict=True):
        residual += frame.weight * (r**2).mean(dim=1, keepdim=True)
        image = frame.image
        gy = F.pad(image[..., 1:, :] - image[..., :-1, :], (0, 0, 0, 1))
        gx = F.pad(image[..., :, 1:] - image[..., :, :-1], (0, 1, 0, 0))
        gradient2 = (gx**2 + gy**2).mean(dim=1, keepdim=True)
        sensitivity = coc_ddepth_px_per_m(depth_m, frame.lens).abs()
        signal += frame.weight * 0.25 * gradient2 * sensitivity**2
    sigma_m = torch.sqrt(box_filter(residual, window) / (box_filter(signal, window) + 1e-20))
    return 1.0 / (1.0 + sigma_m / options.confidence_ref_m)


IDENTIFIABLE_PX = 0.5


def identifiable(depth_m: torch.Tensor, frames: Sequence[BlurredFrame]) -> torch.Tensor:
    """[1, 1, H, W] in [0, 1]: whether blur can tell depth here at all. The disc PSF is a delta below a CoC of one
    pixel, and beyond the focus distance the CoC tends to its value at infinity: with c the widest frame's CoC at
    each depth, 0 where c ≤ 1 px or c has reached that limit, 1 from IDENTIFIABLE_PX away from either, linear in
    between."""
    widest = max((f.lens for f in frames), key=lambda lens: lens.coc_scale_px)
    coc = coc_diameter_px(depth_m, widest)
    rising = ((coc - 1.0) / IDENTIFIABLE_PX).clamp(0.0, 1.0)
    changing = torch.where(
        depth_m > widest.focus_distance_m, ((widest.coc_scale_px - coc) / IDENTIFIABLE_PX).clamp(0.0, 1.0), 1.0
    )
    return rising * changing
