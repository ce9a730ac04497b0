"""The shipped TUM frame as benchmark input at any size, with depth rescaled to the paper's 0.3–3.8 m."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from defocus_common.sample import fill_invalid_nearest, load_sample_scene


def paper_range_sample(height: int, width: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """(image [1, 3, H, W] linear, depth [1, 1, H, W] in 0.3–3.8 m), bilinearly resized, contiguous."""
    sample = load_sample_scene()
    rgb = torch.from_numpy(sample.rgb_linear).permute(2, 0, 1)[None]
    depth = torch.from_numpy(fill_invalid_nearest(sample.depth_m))[None, None]
    depth = 0.3 + 3.5 * (depth - depth.min()) / (depth.max() - depth.min())
    image = F.interpolate(rgb, (height, width), mode="bilinear", align_corners=False).to(device)
    depth = F.interpolate(depth, (height, width), mode="bilinear", align_corners=False).to(device)
    return image.contiguous(), depth.contiguous()
