"""Prior ``none``: depth from defocus alone, as a smooth bounded field.

The depth field is a global level plus a coarse grid of logits, upsampled bicubically to the image
and squashed by a sigmoid into [0, 1]; the level lets Adam move the whole field at once, the grid
adds the detail. The solver maps the field linearly onto the scene's depth bounds on one side of the
focus distance (blur alone cannot tell the near side from the far side). A total-variation term on
the grid, λ · mean |∇grid|, keeps textureless regions from wandering. The grid spacing sets the
finest depth detail the prior can express.
"""

from __future__ import annotations

import math
from typing import Any

import torch
import torch.nn.functional as F


class SmoothDepthPrior:
    name = "none"
    affine = False

    def __init__(
        self,
        height: int,
        width: int,
        *,
        grid_px: int = 16,
        tv_weight: float = 1e-4,
        lr: float = 0.1,
        device: torch.device | str = "cpu",
    ) -> None:
        if grid_px < 1:
            raise ValueError(f"grid_px must be ≥ 1, got {grid_px}")
        if tv_weight < 0 or not math.isfinite(tv_weight):
            raise ValueError(f"tv_weight must be finite and ≥ 0, got {tv_weight}")
        if lr <= 0 or not math.isfinite(lr):
            raise ValueError(f"lr must be finite and > 0, got {lr}")
        self.size = (height, width)
        self.grid_px, self.tv_weight, self.lr = grid_px, tv_weight, lr
        grid_shape = (1, 1, max(2, math.ceil(height / grid_px) + 1), max(2, math.ceil(width / grid_px) + 1))
        self.level = torch.zeros((), device=device, requires_grad=True)
        self.logits = torch.zeros(grid_shape, device=device, requires_grad=True)

    def param_groups(self, fix_latent: bool) -> list[dict[str, Any]]:
        return [] if fix_latent else [{"params": [self.level, self.logits], "lr": self.lr}]

    def relative_depth(self) -> torch.Tensor:
        up = F.interpolate(self.logits, size=self.size, mode="bicubic", align_corners=True)
        return torch.sigmoid(self.level + up)

    def regulariser(self) -> torch.Tensor:
        g = self.logits
        tv = (g[..., 1:, :] - g[..., :-1, :]).abs().mean() + (g[..., :, 1:] - g[..., :, :-1]).abs().mean()
        return self.tv_weight * tv

    def project(self) -> None:
        return None

    def describe(self) -> dict[str, Any]:
        return {
            "prior": self.name,
            "grid_px": self.grid_px,
            "grid_shape": list(self.logits.shape[-2:]),
            "tv_weight": self.tv_weight,
            "lr": self.lr,
        }
