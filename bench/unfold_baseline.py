"""The unfold-based PyTorch disc blur of Wang et al. 2023 (their LocalDiskBlur), as a benchmark baseline.

Each output pixel gets a kernel from its own CoC; the image is padded, unfolded into K² patches per
pixel and weighted. Memory is B·C·K²·H·W per intermediate, which is what bounds it.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def unfold_disc_blur(image: torch.Tensor, coc_px: torch.Tensor, window: int) -> torch.Tensor:
    """Blur ``image`` [B, C, H, W] with per-pixel discs of diameter ``coc_px`` [B, 1, H, W] in a K×K window."""
    b, c, h, w = image.shape
    r = window // 2
    patches = F.unfold(F.pad(image, (r, r, r, r)), window).view(b, c, window * window, h * w)
    offsets = torch.arange(-r, r + 1, dtype=image.dtype, device=image.device)
    dist = torch.sqrt(offsets.view(-1, 1) ** 2 + offsets.view(1, -1) ** 2).view(1, window * window, 1)
    weights = (0.5 * (coc_px.reshape(b, 1, h * w) + 1.0) - dist).clamp(0.0, 1.0)
    weights = weights / weights.sum(dim=1, keepdim=True)
    return (patches * weights.unsqueeze(1)).sum(dim=2).view(b, c, h, w)
