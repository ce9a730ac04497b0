"""The map from a prior's field to metric depth: the paper's affine d_m = s_max·σ(a)·d + s_min·σ(b) (Marigold),
or the identity for a field that is already depth (prior none); and the affine map's start fitted to a depth."""

from __future__ import annotations

import math
from typing import Any

import torch

from depth_server.solver.filters import quantile


class AffineDepth:
    """The paper's d_m = s_max·σ(a)·d + s_min·σ(b), with a = b = 0 at the start."""

    def __init__(self, s_min: float, s_max: float, lr: float, device: torch.device) -> None:
        self.s_min, self.s_max, self.lr = s_min, s_max, lr
        self.a = torch.zeros((), device=device, requires_grad=True)
        self.b = torch.zeros((), device=device, requires_grad=True)

    def param_groups(self) -> list[dict[str, Any]]:
        return [{"params": [self.a, self.b], "lr": self.lr}]

    def __call__(self, relative: torch.Tensor) -> torch.Tensor:
        return self.s_max * torch.sigmoid(self.a) * relative + self.s_min * torch.sigmoid(self.b)

    def scalars(self) -> torch.Tensor:
        """[2] (α, β) in metres, on the device: read on the host only with other values (see :func:`solve`)."""
        with torch.no_grad():
            return torch.stack([self.s_max * torch.sigmoid(self.a), self.s_min * torch.sigmoid(self.b)])

    def alpha_beta(self) -> tuple[float, float]:
        alpha, beta = self.scalars().tolist()
        return alpha, beta

    def depth_range(self) -> tuple[float, float]:
        return 0.0, self.s_min + self.s_max


class MetricDepth:
    """The identity, for a prior whose field is already depth in metres within [lo, hi] (prior ``none``)."""

    def __init__(self, lo: float, hi: float) -> None:
        self.lo, self.hi = lo, hi

    def param_groups(self) -> list[dict[str, Any]]:
        return []

    def __call__(self, depth_m: torch.Tensor) -> torch.Tensor:
        return depth_m

    def scalars(self) -> torch.Tensor:
        return torch.zeros(0)

    def alpha_beta(self) -> tuple[None, None]:
        return None, None

    def depth_range(self) -> tuple[float, float]:
        return self.lo, self.hi


def fit_affine(mapping: AffineDepth, relative: torch.Tensor, depth_m: torch.Tensor, confidence: torch.Tensor) -> None:
    """Start a, b from the least-squares fit depth_m ≈ α·relative + β on the more confident half of the
    pixels (α, β kept inside the affine map's open ranges (0, s_max) and (0, s_min))."""
    mask = (confidence >= quantile(confidence.float(), 0.5).to(confidence.dtype)).flatten()
    x, y = relative.flatten()[mask].double(), depth_m.flatten()[mask].double()
    design = torch.stack([x, torch.ones_like(x)], dim=1)
    alpha, beta = torch.linalg.lstsq(design, y[:, None]).solution[:, 0].tolist()
    eps = 1e-3
    alpha = min(max(alpha, eps * mapping.s_max), (1 - eps) * mapping.s_max)
    beta = min(max(beta, eps * mapping.s_min), (1 - eps) * mapping.s_min)
    with torch.no_grad():
        mapping.a.fill_(math.log(alpha / (mapping.s_max - alpha)))
        mapping.b.fill_(math.log(beta / (mapping.s_min - beta)))
