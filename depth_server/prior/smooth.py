"""Prior ``none``: depth from defocus alone — the cost volume's depth, refined as a smooth correction.

The solver first estimates depth per pixel with the defocus cost volume
(:mod:`depth_server.solver.cost_volume`) and hands its inverse depth to :meth:`SmoothDepthPrior.initialise`.
The prior's parameters are then a coarse grid (every ``grid_px`` pixels) of inverse-depth offsets,
zero at the start, upsampled bicubically and added to that start: the exact scatter model corrects
what the shift-invariant cost volume got wrong at low spatial frequency, while the per-pixel detail of
the estimate stays. A total-variation term on the grid, λ · mean |∇grid| (in 1/m), keeps the
correction smooth. Depth is 1 / clamp(u, 1/far, 1/near) in metres.
"""

from __future__ import annotations

import math
from typing import Any

import torch
import torch.nn.functional as F

from defocus_common.errors import InputError


class SmoothDepthPrior:
    name = "none"
    affine = False  # metric: relative_depth() is already in metres, within the bounds given to initialise()

    def __init__(
        self,
        height: int,
        width: int,
        *,
        grid_px: int = 8,
        tv_weight: float = 1e-6,
        lr: float = 2e-3,
        device: torch.device | str = "cpu",
    ) -> None:
        if grid_px < 1:
            raise InputError(f"grid_px must be ≥ 1, got {grid_px}")
        if tv_weight < 0 or not math.isfinite(tv_weight):
            raise InputError(f"tv_weight must be finite and ≥ 0, got {tv_weight}")
        if lr <= 0 or not math.isfinite(lr):
            raise InputError(f"lr must be finite and > 0, got {lr}")
        self.size = (height, width)
        self.grid_px, self.tv_weight, self.lr = grid_px, tv_weight, lr
        grid_shape = (1, 1, max(2, math.ceil(height / grid_px) + 1), max(2, math.ceil(width / grid_px) + 1))
        self.offsets = torch.zeros(grid_shape, device=device, requires_grad=True)
        self.start: torch.Tensor | None = None
        self.inverse_bounds = (0.0, math.inf)

    def initialise(self, inverse_depth: torch.Tensor, inverse_bounds: tuple[float, float]) -> None:
        """Start from ``inverse_depth`` [1, 1, H, W] (1/m), kept within ``inverse_bounds`` (1/far, 1/near)."""
        if tuple(inverse_depth.shape[-2:]) != self.size:
            raise InputError(f"inverse_depth must be {list(self.size)}, got {list(inverse_depth.shape[-2:])}")
        lo, hi = inverse_bounds
        if not 0.0 <= lo < hi:
            raise InputError(f"inverse depth bounds must satisfy 0 ≤ lo < hi, got {lo}, {hi}")
        self.inverse_bounds = (lo, hi)
        self.start = inverse_depth.detach().to(self.offsets.dtype).clamp(lo, hi)

    def param_groups(self, fix_latent: bool) -> list[dict[str, Any]]:
        return [] if fix_latent else [{"params": [self.offsets], "lr": self.lr}]

    def relative_depth(self) -> torch.Tensor:
        """Depth in metres [1, 1, H, W] (this prior is metric: the solver maps it by the identity)."""
        if self.start is None:
            raise RuntimeError("SmoothDepthPrior.initialise must be called with a start before solving")
        up = F.interpolate(self.offsets, size=self.size, mode="bicubic", align_corners=True)
        lo, hi = self.inverse_bounds
        return 1.0 / (self.start + up).clamp(max(lo, 1e-6), hi)

    def regulariser(self) -> torch.Tensor:
        g = self.offsets
        tv = (g[..., 1:, :] - g[..., :-1, :]).abs().mean() + (g[..., :, 1:] - g[..., :, :-1]).abs().mean()
        return self.tv_weight * tv

    def project(self) -> None:
        return None

    def describe(self) -> dict[str, Any]:
        return {
            "prior": self.name,
            "grid_px": self.grid_px,
            "grid_shape": list(self.offsets.shape[-2:]),
            "tv_weight": self.tv_weight,
            "lr": self.lr,
        }
