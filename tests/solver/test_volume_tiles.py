"""The cost volume in tiles and coarse to fine, against the whole frame swept over every hypothesis."""

import dataclasses
import itertools
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from capture_agent.sim.optics import render_defocus as sim_render
from defocus_common.lens import PAPER_LENS
from defocus_common.solve_options import SolveOptions
from depth_server.optics.diffraction import Diffraction
from depth_server.solver import cost_volume as cost_volume_module
from depth_server.solver import scorer, volume_tiles
from depth_server.solver.cost_volume import _BestHypothesis, cost_volume
from depth_server.solver.frames import BlurredFrame, DefocusInputs, Stopped
from depth_server.solver.hypotheses import coc_at_inverse, inverse_depth_hypotheses
from depth_server.solver.polish import polish_inverse_depth
from depth_server.solver.scene_solve import CLASSIC_BASELINE, HALF_RESOLUTION, classic_baseline
from depth_server.solver.volume_tiles import _runs, bands, halved, plan_tiles, upsampled
from tests.support.scenes import texture

AIF_LENS, LENS = PAPER_LENS.with_f_number(22.0), PAPER_LENS.with_f_number(8.0)


def _step_scene(height: int, width: int, dtype: torch.dtype, diffraction: Diffraction | None = None) -> DefocusInputs:
    """A textured frame with a depth step (1.0 m left of a third of the width, 2.2 m beyond), rendered by the
    simulator at f/22 (the AIF) and f/8."""
    image = texture(height, width).astype(np.float64)
    depth = np.full((height, width), 2.2)
    depth[:, : width // 3] = 1.0

    def render(lens):
        out = sim_render(image, depth, lens)
        return torch.from_numpy(np.ascontiguousarray(out)).permute(2, 0, 1)[None].to(dtype)

    return DefocusInputs(render(AIF_LENS), (BlurredFrame(render(LENS), LENS),), AIF_LENS, diffraction=diffraction)


def _tiled(monkeypatch, tile_px: int) -> None:
    monkeypatch.setattr(volume_tiles, "TILE_PX", tile_px)
    monkeypatch.setattr(volume_tiles, "TILE_PIXELS", 0)


@pytest.mark.parametrize("diffraction", [None, Diffraction(32e-6, 22.0)])
def test_tiles_give_the_whole_frames_volume(monkeypatch, diffraction):
    inputs = _step_scene(70, 90, torch.float64, diffraction)
    whole = cost_volume(inputs, coarse_to_fine=False)
    _tiled(monkeypatch, 24)  # 3 × 4 tiles: corners, edges and inner ones, each with its margin cut
    assert len(plan_tiles(70, 90, 7, 24)) == 12
    tiled = cost_volume(inputs, coarse_to_fine=False)
    np.testing.assert_allclose(tiled.cost.numpy(), whole.cost.numpy(), rtol=1e-9, atol=1e-15)
    # where the cost curve is flat (confidence 0: at the step, its costs tie to rounding) any minimum is as good
    defined = (whole.confidence > 1e-9).numpy()
    assert defined.mean() > 0.6
    for name in ("inverse_depth", "confidence"):
        tiled_field, whole_field = (getattr(r, name).numpy()[defined] for r in (tiled, whole))
        np.testing.assert_allclose(tiled_field, whole_field, rtol=1e-9, atol=1e-12)


def test_the_cost_curve_searched_in_blocks_of_pixels_gives_the_whole_frames_volume(monkeypatch):
    inputs = _step_scene(40, 50, torch.float32)
    whole = cost_volume(inputs, coarse_to_fine=False)
    made = []
    refine = scorer._refine_block
    monkeypatch.setattr(scorer, "_refine_block", lambda v, t: made.append(v.shape[1]) or refine(v, t))
    monkeypatch.setattr(scorer, "SAMPLES_BYTES", 17 * 4 * 300)  # blocks of 300 (or 566) of 2000 pixels
    monkeypatch.setattr(scorer, "SAMPLES_WHOLE_BYTES", 0)
    blocked = cost_volume(inputs, coarse_to_fine=False)
    assert set(made) >= {300, 2000 % 300, 566, 2000 % 566}  # the first segment of a piece has 17 samples, others 9
    for name in ("depth_m", "confidence", "cost"):
        assert torch.equal(getattr(blocked, name), getattr(whole, name)), name


def test_the_polish_in_tiles_is_the_whole_frames(monkeypatch):
    inputs = _step_scene(60, 80, torch.float64)
    inverse = torch.full((1, 1, 60, 80), 1 / 2.1, dtype=torch.float64)
    inverse[..., : 80 // 3] = 1 / 1.05
    smooth = torch.ones_like(inverse, dtype=torch.bool)
    smooth[..., 20:30] = False  # the step: left as it is
    monkeypatch.setattr("depth_server.solver.polish.POLISH_TILE_PX", 1000)  # one tile: the whole frame
    whole = polish_inverse_depth(inputs, inverse, smooth, window=15, smooth_px=21)
    monkeypatch.setattr("depth_server.solver.polish.POLISH_TILE_PX", 24)
    tiled = polish_inverse_depth(inputs, inverse, smooth, window=15, smooth_px=21)
    np.testing.assert_allclose(tiled.numpy(), whole.numpy(), rtol=1e-9)
    assert float((whole - inverse).abs().max()) > 1e-3  # it moved the depth


def test_a_tiles_margin_covers_the_kernels_and_the_window():
    tiles = plan_tiles(100, 130, 7, 40)
    covered = np.zeros((100, 130), int)
    for tile in tiles:
        covered[tile.rows, tile.cols] += 1
        assert tile.region_rows.start == max(0, tile.rows.start - 7)
        assert tile.region_rows.stop == min(100, tile.rows.stop + 7)
        rows, cols = tile.inner()
        region = np.arange(100 * 130).reshape(100, 130)[tile.region_rows, tile.region_cols]
        np.testing.assert_array_equal(region[rows, cols], np.arange(100 * 130).reshape(100, 130)[tile.rows, tile.cols])
        frame = torch.arange(1.0, 100 * 130 + 1).reshape(1, 1, 100, 130)
        padded = F.pad(frame, (5, 5, 5, 5))  # the crop is the frame zero padded by the reach, cut to the region
        expected = padded[..., tile.region_rows.start : tile.region_rows.stop + 10,
                          tile.region_cols.start : tile.region_cols.stop + 10]  # fmt: skip
        assert torch.equal(tile.crop(frame, 5), expected)
    np.testing.assert_array_equal(covered, 1)  # every pixel in exactly one tile


def test_runs_hold_every_needed_hypothesis_and_begin_and_end_where_the_whole_sweep_interpolates():
    rng = np.random.default_rng(3)
    for _ in range(200):
        n = int(rng.integers(8, 60))
        breaks = frozenset({0, *(int(k) for k in rng.choice(np.arange(2, n - 2), size=rng.integers(0, 4)))})
        breaks = frozenset(b for b in breaks if all(abs(b - c) >= 2 for c in breaks if c != b) or b == 0)
        needed = list(rng.random(n) < rng.uniform(0.02, 0.4))
        if not any(needed):
            continue
        runs = _runs(needed, breaks)
        inside = np.zeros(n, bool)
        for lo, hi in runs:
            inside[lo : hi + 1] = True
            assert hi - lo >= 2
            assert not (lo not in breaks and lo + 1 in breaks)  # would leave [lo, lo+1] to no triple of the run
            assert not (hi - 1 in breaks and hi < n - 1)  # [hi-1, hi] needs the hypothesis after hi
        assert inside[np.asarray(needed)].all()
        assert all(b[0] - a[1] > 3 for a, b in itertools.pairwise(runs))  # gaps of three or less joined


def test_bands_take_each_tiles_depths_and_skip_what_lies_between():
    hypotheses = inverse_depth_hypotheses([LENS, AIF_LENS], "far", None, None)
    u = hypotheses.inverse_depth
    n = len(u)
    inverse = torch.full((1, 1, 40, 80), float(u[n // 5]), dtype=torch.float64)
    inverse[..., 40:] = float(u[4 * n // 5])  # the right half far from the left: the tile across both has two runs
    tiles = plan_tiles(40, 80, 7, 40)
    scale = LENS.coc_scale_px * LENS.focus_distance_m
    assert len(bands(tiles, hypotheses, inverse, scale, reach_px=1)[0]) == 2  # column 40 is within reach
    left, right = bands(tiles, hypotheses, inverse, scale, reach_px=0)
    assert len(left) == 1 and left[0][0] <= n // 5 <= left[0][1] and left[0][1] < 4 * n // 5
    assert len(right) == 1 and right[0][0] <= 4 * n // 5 <= right[0][1] and right[0][0] > n // 5
    tiles = plan_tiles(40, 80, 7, None)
    (both,) = bands(tiles, hypotheses, inverse, scale)
    assert len(both) == 2 and both[0][1] < both[1][0]
    widths = [hi - lo for lo, hi in both]
    coc_width = [float(coc_at_inverse(LENS, u[hi : hi + 1]) - coc_at_inverse(LENS, u[lo : lo + 1])) for lo, hi in both]
    for px in coc_width:
        assert abs(px) >= 2 * volume_tiles.BAND_MARGIN_PX  # the margin on both sides, in CoC pixels
    assert max(widths) <= 2 * volume_tiles.BAND_MARGIN_PX / hypotheses.step_px + 2  # no wider than the margins ask
    assert sum(widths) < 0.6 * n


def test_halving_bins_the_images_and_halves_every_coc():
    inputs = _step_scene(31, 41, torch.float64, Diffraction(32e-6, 22.0))
    half = halved(inputs)
    assert half.aif.shape[-2:] == (15, 20)
    np.testing.assert_allclose(float(half.aif[0, 1, 3, 4]), float(inputs.aif[0, 1, 6:8, 8:10].mean()), rtol=1e-12)
    assert half.frames[0].lens.coc_scale_px == pytest.approx(inputs.frames[0].lens.coc_scale_px / 2)
    assert half.aif_lens.coc_scale_px == pytest.approx(AIF_LENS.coc_scale_px / 2)
    assert half.diffraction.pixel_pitch_m == pytest.approx(64e-6)
    field = torch.arange(6.0).reshape(1, 1, 2, 3)
    up = upsampled(field, 5, 7)
    assert up.shape[-2:] == (5, 7) and float(up[0, 0, 1, 1]) == 0.0 and float(up[0, 0, 4, 6]) == 5.0


def test_coarse_to_fine_gives_the_whole_volumes_depth_in_fewer_hypotheses(monkeypatch):
    inputs = _step_scene(96, 128, torch.float64)
    whole = cost_volume(inputs, coarse_to_fine=False)
    _tiled(monkeypatch, 32)
    counted = []
    fine = cost_volume(inputs, coarse_to_fine=True, progress=lambda done, total: counted.append((done, total)))
    swept = counted[-1][1]  # the fine pass's tile-hypotheses; the half-resolution pass reported first
    assert swept < 0.8 * len(plan_tiles(96, 128, 7, 32)) * whole.hypotheses
    inner = (..., slice(8, -8), slice(8, -8))
    same = (fine.inverse_depth - whole.inverse_depth)[inner].abs() <= 1e-9 * whole.inverse_depth[inner]
    assert float(same.double().mean()) > 0.97
    assert float(fine.depth_m[inner].median()) == pytest.approx(float(whole.depth_m[inner].median()), rel=1e-6)
    assert [d for d, _ in counted if _ == swept] == list(range(1, swept + 1))  # every tile-hypothesis, in order


def test_should_stop_is_asked_before_every_hypothesis_of_every_tile(monkeypatch):
    inputs = _step_scene(40, 56, torch.float32)
    _tiled(monkeypatch, 20)
    asked = []
    done = []
    cost_volume(inputs, coarse_to_fine=False, should_stop=lambda: asked.append(1) and False,
                progress=lambda d, total: done.append((d, total)))  # fmt: skip
    assert len(asked) == done[-1][1] == done[-1][0] == len(plan_tiles(40, 56, 7, 20)) * cost_volume(inputs).hypotheses
    asked.clear()
    with pytest.raises(Stopped, match=r"stopped at hypothesis \d+ of"):
        cost_volume(inputs, coarse_to_fine=False, should_stop=lambda: asked.append(1) or len(asked) > 30)
    assert len(asked) == 31


def test_the_half_resolution_pass_sees_the_same_scene():
    inputs = _step_scene(96, 128, torch.float64)
    coarse = cost_volume(halved(inputs), coarse_to_fine=False)
    depth = coarse.depth_m[0, 0]
    assert float(depth[8:-8, 4:16].median()) == pytest.approx(1.0, rel=0.03)
    assert float(depth[8:-8, 30:-4].median()) == pytest.approx(2.2, rel=0.03)


def test_the_parabola_through_the_best_hypothesis_finds_a_parabolas_vertex_and_keeps_the_best_at_a_runs_end():
    vertex = torch.tensor([[[[3.3, 0.0, 2.0, 5.5]]]], dtype=torch.float64)
    tracked = _BestHypothesis(vertex)
    for k in range(7):  # a parabola at each pixel, 1 + 2·(k − vertex)²; a flat line at the third
        cost = 1.0 + 2.0 * (k - vertex) ** 2
        cost[..., 2] = 4.0
        tracked.update(k, cost)
    value, position = tracked.parabola_minimum()
    np.testing.assert_allclose(position[0, 0, 0].numpy(), [3.3, 0.0, 0.0, 5.5], atol=1e-12)  # the first run end, flat
    np.testing.assert_allclose(value[0, 0, 0].numpy(), [1.0, 1.0, 4.0, 1.0], atol=1e-12)
    assert position.dtype == torch.float64


def test_the_tracked_best_hypothesis_and_its_second_minimum_match_the_whole_curve():
    # Per pixel (column) a cost curve over 9 hypotheses: its lowest cost, where, the costs beside it, against the whole
    # curve read at once; and the second (the lowest cost two or more hypotheses after the best of its time). The
    # curves: a second minimum after the lowest (the second is it); a second minimum before the lowest, and minima
    # that alternate (the best jumps two or more ahead: two minima, the best is its own second); a descent (none).
    curves = torch.tensor([[0.5, 2.0, 3.0, 3.0, 1.5, 4.0, 0.9, 4.0, 6.0],
                           [1.0, 5.0, 5.0, 5.0, 0.5, 2.0, 3.0, 4.0, 6.0],
                           [4.0, 6.0, 3.0, 6.0, 2.0, 6.0, 1.0, 6.0, 7.0],
                           [9.0, 8.0, 7.0, 6.0, 5.0, 4.0, 3.0, 2.0, 2.5]], dtype=torch.float64).T  # fmt: skip
    tracked = _BestHypothesis(curves[0][None, None, None])
    for k, cost in enumerate(curves):
        tracked.update(k, cost[None, None, None])
    index = curves.argmin(dim=0)
    assert tracked.index[0, 0, 0].tolist() == index.tolist()
    assert tracked.best[0, 0, 0].tolist() == curves.min(dim=0).values.tolist()
    for pixel, at in enumerate(index.tolist()):
        column = curves[:, pixel]
        assert float(tracked.left[0, 0, 0, pixel]) == (float(column[at - 1]) if at > 0 else math.inf)
        assert float(tracked.right[0, 0, 0, pixel]) == float(column[at + 1])
    after = min(float(c) for c in curves[int(index[0]) + 2 :, 0])
    assert tracked.second[0, 0, 0].tolist() == [after, 0.5, 1.0, math.inf]


def test_the_volume_by_parabola_finds_the_curves_depths_and_places_the_bands(monkeypatch):
    inputs = _step_scene(96, 128, torch.float64)
    curve, parabola = cost_volume(inputs, coarse_to_fine=False), cost_volume(inputs, coarse_to_fine=False, curve=False)
    inner = (..., slice(8, -8), slice(8, -8))
    relative = ((parabola.inverse_depth - curve.inverse_depth) / curve.inverse_depth)[inner].abs()
    assert float(relative.median()) < 0.01 and float((relative < 0.03).double().mean()) > 0.9
    for columns, depth in ((slice(4, 36), 1.0), (slice(50, -8), 2.2)):
        assert float(parabola.depth_m[0, 0, 8:-8, columns].median()) == pytest.approx(depth, rel=0.03)
    counted = []
    monkeypatch.setattr(cost_volume_module, "cost_volume", lambda *a, **k: counted.append(k["curve"]) or
                        cost_volume(*a, **k))  # fmt: skip
    cost_volume(inputs, coarse_to_fine=True)
    assert counted == [False]  # the half-resolution pass, whose depth only places the bands


def test_the_volume_is_coarse_to_fine_by_default_from_its_size_and_never_on_both_sides(monkeypatch):
    inputs = _step_scene(64, 80, torch.float32)
    small = cost_volume(inputs)
    assert small.coarse_hypotheses is None and small.swept_share == 1.0 and "coarse_to_fine" not in small.describe()
    assert volume_tiles.tile_size(640 * 480, banded=False) is None  # swept whole: no margins to pay for
    assert volume_tiles.tile_size(2808 * 1872, banded=False) == volume_tiles.TILE_PX  # memory stays a tile's
    monkeypatch.setattr(volume_tiles, "TILE_PX", 32)
    monkeypatch.setattr(volume_tiles, "COARSE_MIN_PIXELS", 64 * 80)
    large = cost_volume(inputs)
    assert large.coarse_hypotheses is not None and large.coarse_hypotheses < large.hypotheses
    assert large.describe()["coarse_to_fine"]["swept_share"] == pytest.approx(large.swept_share, abs=1e-3)
    assert large.swept_share < 1.0
    both = cost_volume(dataclasses.replace(inputs, side="both", near_m=0.5))
    assert both.coarse_hypotheses is None


def test_the_classic_baseline_of_a_large_frame_is_solved_at_half_resolution_and_named_so(monkeypatch):
    inputs = _step_scene(96, 128, torch.float32)
    frames = list(inputs.frames)
    full, name = classic_baseline(inputs.aif, frames, SolveOptions(), None)
    assert name == CLASSIC_BASELINE and full.shape == (96, 128)
    monkeypatch.setattr("depth_server.solver.scene_solve.CLASSIC_HALF_PIXELS", 96 * 128)
    half, name = classic_baseline(inputs.aif, frames, SolveOptions(), None)
    assert name == CLASSIC_BASELINE + HALF_RESOLUTION and half.shape == (96, 128)
    for columns, truth in ((slice(6, 36), 1.0), (slice(50, -8), 2.2)):  # the AIF taken as sharp: biased short
        for depth in (full, half):
            assert float(np.median(depth[8:-8, columns])) == pytest.approx(truth, rel=0.15), (truth, depth is half)
