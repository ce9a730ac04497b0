"""Filters of [B, C, H, W] fields that the weight-free depth uses: box means, separable medians, local planes,
and the cost's aggregation (a box, or kornia's guided filter); and the quantiles the solve reads of them."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch
import torch.nn.functional as F


def box_filter(x: torch.Tensor, window: int) -> torch.Tensor:
    """Mean over a ``window``×``window`` box (odd) of [B, C, H, W], clipped at the borders (the mean of the
    pixels inside the frame): separable sums over zero-padded windows, over the number of pixels inside."""
    r = window // 2
    h, w = x.shape[-2:]
    sums = F.pad(x, (0, 0, r, r)).unfold(-2, window, 1).sum(dim=-1)
    sums = F.pad(sums, (r, r, 0, 0)).unfold(-1, window, 1).sum(dim=-1)

    def inside(n: int) -> torch.Tensor:
        i = torch.arange(n, device=x.device, dtype=x.dtype)
        return (i + r).clamp(max=n - 1) - (i - r).clamp(min=0) + 1

    return sums / (inside(h)[:, None] * inside(w)[None, :])


def separable_median(x: torch.Tensor, window: int, step: int = 1) -> torch.Tensor:
    """The median over ``window`` pixels (odd) along each column, then along each row, of [B, C, H, W] (borders
    replicated): a robust smoother that keeps steps and, for a window's symmetric samples of a plane, the plane
    (Narendra's separable median; O(window) per pixel, where the square median is O(window²)).

    With ``step`` > 1 it is taken at every ``step``-th pixel of each axis (step² times less work) and interpolated
    bilinearly in between: for a field that is smooth at the window's scale."""
    if step == 1:
        return _median_along_both(x, window, 1)
    h, w = x.shape[-2:]
    rows, cols = -(-(h - 1) // step) * step + 1, -(-(w - 1) // step) * step + 1  # whole steps (padded by replication)
    coarse = _median_along_both(F.pad(x, (0, cols - w, 0, rows - h), mode="replicate"), window, step)
    return F.interpolate(coarse, size=(rows, cols), mode="bilinear", align_corners=True)[..., :h, :w]


def _median_along_both(x: torch.Tensor, window: int, step: int) -> torch.Tensor:
    # NumPy's partition on the CPU: the middle of each window by selection, 4.6× torch's median there (126 → 27 ms
    # for 41 px on 640×520), the same values; torch's where a window holds NaN (which it spreads) or on a GPU
    select = _PartitionMiddle() if x.device.type == "cpu" and not bool(x.isnan().any()) else _middle_by_median
    columns = _median_along_columns(x, window, step, select)
    return _median_along_columns(columns.transpose(-1, -2), window, step, select).transpose(-1, -2)


def _middle_by_median(windows: torch.Tensor) -> torch.Tensor:
    """The median of each window [..., n, window] (odd): [..., n]."""
    return windows.median(dim=-1).values


class _PartitionMiddle:
    """:func:`_middle_by_median` of CPU windows without NaN, by NumPy's selection in place on their copy in one buffer
    that every band reuses (a copy allocated a band fragmented the heap: a 2808×1872 median peaked 0.7 GB higher
    with bands of 8 million values)."""

    def __init__(self) -> None:
        self.buffer: np.ndarray | None = None

    def __call__(self, windows: torch.Tensor) -> torch.Tensor:
        source = windows.numpy()
        size = source.size
        if self.buffer is None or self.buffer.size < size or self.buffer.dtype != source.dtype:
            self.buffer = np.empty(size, dtype=source.dtype)
        values = self.buffer[:size].reshape(source.shape)
        np.copyto(values, source)
        middle = values.shape[-1] // 2
        values.partition(middle, axis=-1)
        return torch.from_numpy(values[..., middle].copy())


MEDIAN_BAND_ELEMENTS = 1 << 23  # a band's unfolded copy (window × its rows × width): memory stays O(H·W)


def _median_along_columns(
    x: torch.Tensor, window: int, step: int, select: Callable[[torch.Tensor], torch.Tensor]
) -> torch.Tensor:
    """The median over ``window`` rows (replicated at the borders) at every ``step``-th row of [B, C, H, W], in
    bands of rows, each window's middle taken by ``select``."""
    padded = F.pad(x, (0, 0, window // 2, window // 2), mode="replicate")
    centres = range(0, x.shape[-2], step)
    per_band = max(1, MEDIAN_BAND_ELEMENTS // (window * x[..., :1, :].numel()))
    bands = []
    for k in range(0, len(centres), per_band):
        n = min(per_band, len(centres) - k)
        rows = padded[..., centres[k] : centres[k] + (n - 1) * step + window, :]
        # each column made contiguous first: a median over contiguous windows is a fifth faster
        columns = rows.transpose(-1, -2).contiguous()
        bands.append(select(columns.unfold(-1, window, step)).transpose(-1, -2))
    return torch.cat(bands, dim=-2)


PLANE_ROWS = 256
"""Rows of :func:`local_plane`'s fit at a time (with the window's halo): a 2808-wide band's nine float64 moments and
their solution are about 0.1 GB, a whole 2808×1872 frame's took 1 GB at once."""


def local_plane(inverse: torch.Tensor, mask: torch.Tensor, window: int, ridge_px2: float = 1e-3) -> torch.Tensor:
    """At every pixel, the least-squares plane a + b·x + c·y through the ``mask``ed values of ``inverse`` in the
    ``window``×``window`` box around it, evaluated there ([1, 1, H, W] float64; NaN where the box holds no masked
    pixel). Inverse depth is affine in the image coordinates on any plane of the scene, so a plane is kept exactly,
    also where the mask cuts the box (a box mean would pull a slope toward the masked pixels' centroid).
    ``ridge_px2`` is added to the coordinates' variances (a full box's are window²/12): a box whose masked pixels
    lie on a line still fits. Fitted PLANE_ROWS rows at a time, each band with the window's halo of rows around
    it, so that the result is the whole frame's."""
    h = inverse.shape[-2]
    r = window // 2
    plane = torch.empty((*inverse.shape[:-3], 1, *inverse.shape[-2:]), dtype=torch.float64, device=inverse.device)
    for top in range(0, h, PLANE_ROWS):
        bottom = min(top + PLANE_ROWS, h)
        lo, hi = max(top - r, 0), min(bottom + r, h)
        band = _plane_band(inverse[..., lo:hi, :], mask[..., lo:hi, :], window, ridge_px2, lo - h / 2)
        plane[..., top:bottom, :] = band[..., top - lo : bottom - lo, :]
    return plane


def _plane_band(inverse: torch.Tensor, mask: torch.Tensor, window: int, ridge_px2: float, y0: float) -> torch.Tensor:
    """:func:`local_plane` of rows whose first is at y = ``y0`` (x and y centred on the whole frame), [B, 1, h, W];
    correct on the rows a window's halo away from a cut edge."""
    u, m = inverse.double(), mask.double()
    h, w = u.shape[-2:]
    y, x = torch.meshgrid(
        torch.arange(h, dtype=torch.float64, device=u.device) + y0,
        torch.arange(w, dtype=torch.float64, device=u.device) - w / 2,
        indexing="ij",
    )
    x, y = x.expand_as(u), y.expand_as(u)
    factors = ((), (x,), (y,), (u,), (x, x), (y, y), (x, y), (x, u), (y, u))
    moments = torch.empty((u.shape[0], len(factors), h, w), dtype=torch.float64, device=u.device)
    for i, product in enumerate(factors):  # one at a time: the nine filtered at once took 1 GB more at 5 MP
        term = m
        for factor in product:
            term = term * factor
        moments[:, i : i + 1] = box_filter(term, window)
    share, sums = moments[:, :1], moments[:, 1:]
    mx, my, mu, xx, yy, xy, xu, yu = (sums / share).unbind(1)
    cxx, cyy, cxy = xx - mx * mx + ridge_px2, yy - my * my + ridge_px2, xy - mx * my
    cxu, cyu = xu - mx * mu, yu - my * mu
    det = cxx * cyy - cxy * cxy
    slope_x, slope_y = (cyy * cxu - cxy * cyu) / det, (cxx * cyu - cxy * cxu) / det
    return (mu + slope_x * (x[:, 0] - mx) + slope_y * (y[:, 0] - my))[:, None]


def aggregate(cost: torch.Tensor, guide: torch.Tensor | None, window: int, eps: float) -> torch.Tensor:
    """A box mean, or with a guide kornia's (fast, subsampled) guided filter."""
    if guide is None:
        return box_filter(cost, window)
    from kornia.filters import guided_blur

    return guided_blur(guide, cost, window, eps, subsample=2)


def quantile(values: torch.Tensor, q: float) -> torch.Tensor:
    """The ``q``-quantile (0 ≤ q ≤ 1) of all of ``values``, a 0-dim tensor: linear between the two order statistics
    around q·(n − 1), as ``torch.quantile``, from two k-th values instead of a sort (3.5× faster on 5 megapixels,
    12× on 0.3; and ``torch.quantile`` refuses more than 16 million values, a 21-megapixel frame's RGB)."""
    flat = values.flatten()
    if flat.numel() == 0 or not 0.0 <= q <= 1.0:
        raise ValueError(f"quantile {q} of {flat.numel()} values: needs 0 ≤ q ≤ 1 and at least one value")
    position = q * (flat.numel() - 1)
    below = math.floor(position)
    low = flat.kthvalue(below + 1).values
    if position == below:
        return low
    return torch.lerp(low, flat.kthvalue(below + 2).values, position - below)
