"""How the cost volume covers a large frame: in tiles, each over the hypotheses its pixels need (coarse to fine).

Tiles: a frame of more than TILE_PIXELS is cut into tiles of about TILE_PX. Each is swept on a crop of the frame
(zero padded at the frame's edges by the kernels' reach) that reaches ``margin`` px of aggregation and the kernels'
reach beyond it, so every residual its aggregation reads is the whole frame's: a box aggregation's fields are the
whole frame's exactly, and memory is a tile's.

Bands: a frame of at least COARSE_MIN_PIXELS is first solved at half resolution (:func:`halved`: 2×2 bins, the pixel
pitch doubled, so every CoC halves and so does the number of hypotheses), each pixel's depth there from the parabola
through its best hypothesis and the two beside it (``cost_volume(curve=False)``: no products of neighbouring hypotheses,
no sampled curve; at 2808×1872 the half- and quarter-resolution passes took 6.9 s instead of 10.7 s, the bands swept
51 % of the pixel-hypotheses instead of 48 %, and the volume's depth changed at 0.08 % of the pixels). Each tile is then
swept only over the hypotheses within BAND_MARGIN_PX of CoC of any of its pixels' coarse inverse depths (:func:`bands`:
runs of them). Where a pixel's minimum lies in that band its result is the whole volume's; where the band cuts its cost
curve the best hypothesis lies on the band's edge, has no neighbour there and its confidence is zero (it is filled from
its neighbours, as a textureless pixel is).
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Iterator
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from defocus_common.lens import ThinLens
from depth_server.solver.frames import DefocusInputs
from depth_server.solver.hypotheses import Hypotheses
from depth_server.solver.scorer import Scorer, ScoringPlan

TILE_PX = 384
TILE_PIXELS = 1_500_000  # a frame of at most this many pixels is swept whole where it has no bands
COARSE_MIN_PIXELS = 1_200_000
BAND_MARGIN_PX = 1.5


@dataclass(frozen=True)
class Tile:
    """``rows``, ``cols``: the tile in the frame; ``region_rows``, ``region_cols``: what its sweep scores and
    aggregates (the tile and its margin, within the frame), frame coordinates. Its crop of the frame padded by
    ``reach`` px is the region's rows and columns, each ``reach`` wider on both sides."""

    rows: slice
    cols: slice
    region_rows: slice
    region_cols: slice

    def crop(self, frame: torch.Tensor, reach: int) -> torch.Tensor:
        """The crop of a frame [..., H, W] that scores the region: the region and ``reach`` px around it, zeros
        beyond the frame's edges (as the frame padded by ``reach`` would give, without the padded copy)."""
        h, w = frame.shape[-2:]
        r0, r1 = self.region_rows.start - reach, self.region_rows.stop + reach
        c0, c1 = self.region_cols.start - reach, self.region_cols.stop + reach
        inside = frame[..., max(r0, 0) : min(r1, h), max(c0, 0) : min(c1, w)]
        return F.pad(inside, (max(-c0, 0), max(c1 - w, 0), max(-r0, 0), max(r1 - h, 0)))

    def region(self, frame: torch.Tensor) -> torch.Tensor:
        """The region of a field of the whole frame [..., H, W]."""
        return frame[..., self.region_rows, self.region_cols]

    def inner(self) -> tuple[slice, slice]:
        """The tile within its region."""
        dr, dc = self.rows.start - self.region_rows.start, self.cols.start - self.region_cols.start
        return slice(dr, dr + self.rows.stop - self.rows.start), slice(dc, dc + self.cols.stop - self.cols.start)

    @property
    def region_pixels(self) -> int:
        return (self.region_rows.stop - self.region_rows.start) * (self.region_cols.stop - self.region_cols.start)


def _edges(n: int, tile_px: int) -> list[int]:
    count = max(1, round(n / tile_px))
    return [round(i * n / count) for i in range(count + 1)]


def plan_tiles(height: int, width: int, margin: int, tile_px: int | None) -> list[Tile]:
    """Tiles of about ``tile_px`` (None: one, the whole frame) covering a ``height``×``width`` frame, each region
    ``margin`` px wider than its tile where the frame allows."""
    if tile_px is None:
        rows, cols = [0, height], [0, width]
    else:
        rows, cols = _edges(height, tile_px), _edges(width, tile_px)
    return [
        Tile(slice(r0, r1), slice(c0, c1), slice(max(0, r0 - margin), min(height, r1 + margin)),
             slice(max(0, c0 - margin), min(width, c1 + margin)))
        for r0, r1 in itertools.pairwise(rows)
        for c0, c1 in itertools.pairwise(cols)
    ]  # fmt: skip


def tile_size(pixels: int, banded: bool) -> int | None:
    """The cost volume's tiles' size for a frame of ``pixels``: None (whole) where it has no bands and at most
    TILE_PIXELS."""
    return TILE_PX if banded or pixels > TILE_PIXELS else None


def tile_scorers(inputs: DefocusInputs, plan: ScoringPlan, tiles: list[Tile]) -> Iterator[tuple[Tile, Scorer]]:
    """Each tile and the scorer of its crop of ``inputs``' frames (scored as the whole frame is, then padded by the
    kernels' reach), in order."""
    reach = plan.reach
    aifs, images = inputs.scored_images
    for tile in tiles:
        crops = [tile.crop(x, reach) for x in aifs], [tile.crop(x, reach) for x in images]
        yield tile, plan.scorer(inputs, *crops)


def _coarser(lens: ThinLens) -> ThinLens:
    return dataclasses.replace(lens, pixel_pitch_m=2 * lens.pixel_pitch_m)


def halved(inputs: DefocusInputs) -> DefocusInputs:
    """``inputs`` at half resolution: every image binned 2×2 (an odd last row or column left out), every lens's and
    the diffraction's pixel pitch doubled."""
    h, w = inputs.aif.shape[-2:]

    def binned(image: torch.Tensor) -> torch.Tensor:
        return F.avg_pool2d(image[..., : h // 2 * 2, : w // 2 * 2], 2)

    frames = tuple(dataclasses.replace(f, image=binned(f.image), lens=_coarser(f.lens)) for f in inputs.frames)
    diffraction = inputs.diffraction
    return dataclasses.replace(
        inputs, aif=binned(inputs.aif), frames=frames,
        aif_lens=_coarser(inputs.aif_lens) if inputs.aif_lens is not None else None,
        diffraction=dataclasses.replace(diffraction, pixel_pitch_m=2 * diffraction.pixel_pitch_m)
        if diffraction is not None else None,
    )  # fmt: skip


def upsampled(coarse: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """A half-resolution field [1, 1, h, w] at ``height``×``width``: each bin's value on its 2×2 pixels, the last
    row and column repeated where the frame is odd."""
    whole = coarse.repeat_interleave(2, dim=-2).repeat_interleave(2, dim=-1)
    return F.pad(whole, (0, width - whole.shape[-1], 0, height - whole.shape[-2]), mode="replicate")


Band = tuple[int, int]
"""The first and last index of a run of hypotheses a tile is swept over."""


def bands(
    tiles: list[Tile], hypotheses: Hypotheses, inverse: torch.Tensor, slope_px: float, reach_px: int = 1
) -> list[list[Band]]:
    """Each tile's runs of hypotheses (indices of ``hypotheses``): those within BAND_MARGIN_PX of CoC (``slope_px`` =
    |dc/du| of the fastest lens, px·m) of the coarse inverse depth (``inverse``, 1/m, [1, 1, H, W] at the frame's
    resolution) of any pixel within ``reach_px`` of the tile. Runs closer than three hypotheses are joined (each
    run's first two only start its stream), and each run begins and ends so that the segments it holds are those
    the whole sweep interpolates (a piece's first segment with the hypothesis after it, its last with the one
    before)."""
    u = hypotheses.inverse_depth.to(inverse.device)
    n, margin = len(u), BAND_MARGIN_PX / slope_px
    at = inverse.double()[0, 0]
    # each pixel's run: from the hypothesis below its inverse depth − margin to the one above its + margin
    below = (torch.searchsorted(u, (at - margin).contiguous()) - 1).clamp(0, n - 1)
    above = torch.searchsorted(u, (at + margin).contiguous()).clamp(0, n - 1)
    out = []
    for tile in tiles:
        near = (slice(max(0, tile.rows.start - reach_px), tile.rows.stop + reach_px),
                slice(max(0, tile.cols.start - reach_px), tile.cols.stop + reach_px))  # fmt: skip
        opened = torch.bincount(below[near].flatten(), minlength=n + 1)
        closed = torch.bincount(above[near].flatten() + 1, minlength=n + 1)
        out.append(_runs(((opened - closed).cumsum(0)[:n] > 0).tolist(), hypotheses.breaks))
    return out


def _runs(needed: list[bool], breaks: frozenset[int]) -> list[Band]:
    n = len(needed)
    runs: list[list[int]] = []
    for k, wanted in enumerate(needed):
        if wanted:
            if runs and runs[-1][1] >= k - 3:
                runs[-1][1] = k
            else:
                runs.append([k, k])
    fitted: list[Band] = []
    for run in runs:
        lo, hi = _fitted(*run, n, breaks)
        if fitted and fitted[-1][1] >= lo - 3:
            fitted[-1] = (fitted[-1][0], max(hi, fitted[-1][1]))
        else:
            fitted.append((lo, hi))
    return fitted


def _fitted(lo: int, hi: int, n: int, breaks: frozenset[int]) -> Band:
    """The run ``lo``…``hi`` widened until it holds three hypotheses and interpolates its segments as the whole
    sweep does: a piece's last segment with the hypothesis before it, its first with the one after it."""
    while True:
        wider = (max(0, lo - 1), min(n - 1, hi + 1)) if hi - lo < 2 else (lo, hi)
        wider = (wider[0] - (wider[0] not in breaks and wider[0] + 1 in breaks),
                 wider[1] + (wider[1] - 1 in breaks and wider[1] < n - 1))  # fmt: skip
        if wider == (lo, hi):
            return lo, hi
        lo, hi = wider
