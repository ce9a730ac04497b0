"""The defocus cost volume against independent references: numpy loops and the simulator's renders."""

import math

import numpy as np
import pytest
import torch

from capture_agent.sim.optics import render_defocus as sim_render
from defocus_common.lens import PAPER_LENS, ThinLens
from depth_server.optics import DiscPSF, coc_diameter_px
from depth_server.solver import cost_volume as cost_volume_module
from depth_server.solver import filters, scorer
from depth_server.solver.cost_volume import CostVolumeResult, cost_volume
from depth_server.solver.filters import box_filter, local_plane, quantile, separable_median
from depth_server.solver.frames import BlurredFrame, DefocusInputs, Stopped
from depth_server.solver.hypotheses import KINK_LIMIT_PX, inverse_depth_hypotheses
from depth_server.solver.polish import polish_inverse_depth
from depth_server.solver.scorer import lowest_sample, refine_sampled
from depth_server.solver.volume_depth import cost_volume_depth, fill_unconfident, sides_from_neighbours
from tests.support.scenes import slanted_plane, texture


def _tensor(image: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(image, dtype=np.float32)).permute(2, 0, 1)[None]


def _inputs(aif: torch.Tensor, images: list[torch.Tensor], lenses: list[ThinLens], aif_lens: ThinLens | None,
            **bounds: object) -> DefocusInputs:  # fmt: skip
    """The AIF and the blurred frames (weight 1 each) as the cost volume and the polish read them."""
    frames = tuple(BlurredFrame(image, lens) for image, lens in zip(images, lenses, strict=True))
    return DefocusInputs(aif, frames, aif_lens, **bounds)


def test_box_filter_matches_a_brute_force_loop():
    x = torch.rand(1, 2, 13, 17, dtype=torch.float64)
    for window in (1, 3, 7, 41):
        r = window // 2
        expected = np.zeros((1, 2, 13, 17))
        for i in range(13):
            for j in range(17):
                block = x[..., max(0, i - r) : i + r + 1, max(0, j - r) : j + r + 1].numpy()
                expected[..., i, j] = block.mean(axis=(-2, -1))
        np.testing.assert_allclose(box_filter(x, window).numpy(), expected, rtol=1e-12, atol=1e-12)


def _median_loop(x: np.ndarray, window: int) -> np.ndarray:
    """Columns then rows, each pixel's window clipped to the frame and padded with the border value."""
    r, h, w = window // 2, x.shape[-2], x.shape[-1]
    columns = np.empty_like(x)
    for i in range(h):
        rows = [min(max(k, 0), h - 1) for k in range(i - r, i + r + 1)]
        columns[..., i, :] = np.median(x[..., rows, :], axis=-2)
    out = np.empty_like(x)
    for j in range(w):
        cols = [min(max(k, 0), w - 1) for k in range(j - r, j + r + 1)]
        out[..., j] = np.median(columns[..., cols], axis=-1)
    return out


def test_the_separable_median_matches_a_loop_in_bands_and_on_a_coarse_grid(monkeypatch):
    x = torch.rand(1, 2, 23, 31, dtype=torch.float64)
    for band in (1 << 24, 200):  # one band, and a band of a few rows (the large-frame path)
        monkeypatch.setattr("depth_server.solver.filters.MEDIAN_BAND_ELEMENTS", band)
        for window in (1, 5, 21, 61):
            expected = _median_loop(x.numpy(), window)
            np.testing.assert_array_equal(separable_median(x, window).numpy(), expected)
            for step in (2, 4):  # at every step-th pixel the same, bilinear in between
                coarse = separable_median(x, window, step).numpy()
                assert coarse.shape == expected.shape
                grid = (..., slice(None, None, step), slice(None, None, step))
                np.testing.assert_allclose(coarse[grid], expected[grid], rtol=0, atol=1e-15)
                if step == 2:  # halfway between two samples: their mean
                    halfway = (coarse[..., 0, 0] + coarse[..., 2, 0]) / 2
                    np.testing.assert_allclose(coarse[..., 1, 0], halfway, rtol=0, atol=1e-15)
    ramp = torch.linspace(0.2, 0.9, 61, dtype=torch.float64)[None, None, :, None] + torch.zeros(1, 1, 61, 45)
    inner = (..., slice(12, -12), slice(12, -12))  # a plane's windows are symmetric away from the borders: kept
    np.testing.assert_allclose(separable_median(ramp, 21, 4)[inner].numpy(), ramp[inner].numpy(), rtol=0, atol=1e-12)


def test_the_median_by_selection_is_torchs_median_and_a_nan_spreads_as_with_torchs():
    from depth_server.solver.filters import _middle_by_median, _PartitionMiddle

    rng = np.random.default_rng(2)
    x = torch.from_numpy(rng.integers(0, 6, (2, 3, 40, 25)).astype(np.float32))  # many ties
    windows = x.unfold(-1, 7, 1)
    np.testing.assert_array_equal(_PartitionMiddle()(windows).numpy(), _middle_by_median(windows).numpy())
    holed = torch.rand(1, 1, 19, 23, dtype=torch.float64)
    holed[0, 0, 9, 11] = torch.nan  # the windows that hold it are NaN, as np.median and torch's median give
    got = separable_median(holed, 5).numpy()
    np.testing.assert_array_equal(got, _median_loop(holed.numpy(), 5))
    assert np.isnan(got[0, 0, 7:12, 9:14]).all() and np.isfinite(got[0, 0, :5]).all()


def test_quantile_is_numpys_linear_one_also_beyond_torch_quantiles_limit():
    x = torch.from_numpy(np.random.default_rng(3).normal(size=(7, 11, 13)))
    for q in (0.0, 0.1, 0.5, 0.95, 0.999, 1.0):
        assert float(quantile(x, q)) == pytest.approx(float(np.quantile(x.numpy(), q)), rel=0, abs=1e-12)
    assert float(quantile(torch.tensor([2.0]), 0.7)) == 2.0
    many = torch.rand((1 << 24) + 5)  # torch.quantile refuses this many (a 21-megapixel frame's RGB is 63 million)
    with pytest.raises(RuntimeError):
        torch.quantile(many, 0.5)
    assert float(quantile(many, 0.95)) == pytest.approx(float(np.quantile(many.numpy(), 0.95)), abs=1e-6)
    for bad, q in ((torch.zeros(0), 0.5), (x, 1.5)):
        with pytest.raises(ValueError, match="needs 0 ≤ q ≤ 1 and at least one value"):
            quantile(bad, q)


def _volume(inverse_depth: torch.Tensor) -> CostVolumeResult:
    return CostVolumeResult(1 / inverse_depth, inverse_depth, torch.ones_like(inverse_depth), 10, (0.5, 10.0), 0.0)


def test_the_wide_median_quiets_smooth_surfaces_and_leaves_edges_and_small_objects_to_the_narrow_one():
    torch.manual_seed(0)
    h, w = 320, 400
    rows = torch.linspace(0.5, 0.7, h, dtype=torch.float64)[:, None]  # a slanted wall, 1.4–2 m
    truth = (rows + torch.zeros(1, w, dtype=torch.float64))[None, None].clone()
    truth[..., 100:150, 250:300] = 1.0  # a box 1 m away, 50 px wide: smaller than the wide median
    noisy = truth + 0.01 * torch.randn_like(truth)
    narrow, nowhere = cost_volume_depth(_volume(noisy), 41, 1)
    both, smooth = cost_volume_depth(_volume(noisy), 41, 121)
    assert torch.equal(cost_volume_depth(_volume(noisy), 41, 41)[0], narrow)  # at most the narrow window: off
    assert torch.equal(cost_volume_depth(_volume(noisy), 1, 121)[0], noisy)  # no median at all
    assert not bool(nowhere.any()) and bool(smooth[..., 70:-70, 70:190].all()) and not bool(smooth[..., 125, 275])
    wall = torch.zeros_like(truth, dtype=torch.bool)
    wall[..., 70:-70, 70:190] = True  # farther from the box and the borders than the wide median reaches

    def rms(x: torch.Tensor, where: torch.Tensor) -> float:
        return float(((x - truth)[where] ** 2).mean().sqrt())

    assert rms(both, wall) < 0.6 * rms(narrow, wall), (rms(both, wall), rms(narrow, wall))
    box = torch.zeros_like(wall)
    box[..., 104:146, 254:296] = True
    assert float((both - truth)[box].abs().max()) < 0.05  # the box is not smoothed into the wall
    assert rms(both, box) <= 1.05 * rms(narrow, box)


def test_fill_keeps_trusted_pixels_and_gives_the_rest_the_weighted_mean_of_their_neighbours():
    u = torch.full((1, 1, 20, 20), 0.5, dtype=torch.float64)
    u[..., :, 10:] = 0.25
    confidence = torch.ones_like(u)
    confidence[..., 9:11, 8:12] = 0.0  # the least confident pixels, across the step
    u[..., 9:11, 8:12] = 7.0  # an arbitrary minimum: to be replaced
    filled = fill_unconfident(u, confidence, quantile=0.02)
    assert torch.equal(filled[confidence > 0], u[confidence > 0])
    window = 15  # the first window holds trusted pixels: each hole gets their mean in a 15×15 box
    for i, j in ((9, 8), (10, 11)):
        r = window // 2
        block_u = u[0, 0, max(0, i - r) : i + r + 1, max(0, j - r) : j + r + 1]
        block_c = confidence[0, 0, max(0, i - r) : i + r + 1, max(0, j - r) : j + r + 1]
        assert float(filled[0, 0, i, j]) == pytest.approx(float((block_u * block_c).sum() / block_c.sum()))


def _box_sum(x: torch.Tensor, i: int, j: int, window: int) -> float:
    r = window // 2
    return float(x[0, 0, max(0, i - r) : i + r + 1, max(0, j - r) : j + r + 1].sum())


def test_over_both_sides_a_fill_takes_the_side_with_more_confidence_around_it():
    """A step through the focus (2 m): near 1.25 m (u 0.8) left of column 7, far 4 m (u 0.25) beyond. A hole across it
    is filled from one side's trusted pixels, the side with the more confidence in its window, never their mix."""
    focus_inverse = 0.5
    u = torch.full((1, 1, 24, 30), 0.25, dtype=torch.float64)
    u[..., :, :7] = 0.8
    confidence = torch.rand(u.shape, generator=torch.Generator().manual_seed(1), dtype=torch.float64) + 0.5
    confidence[..., 8:14, 5:12] = 0.0
    u[..., 8:14, 5:12] = 3.0
    filled = fill_unconfident(u, confidence, quantile=42 / u.numel(), focus_inverse=focus_inverse)
    mixed = fill_unconfident(u, confidence, quantile=42 / u.numel())
    assert torch.equal(filled[confidence > 0], u[confidence > 0])
    for i in range(8, 14):
        for j in range(5, 12):  # the first window (15 px) holds trusted pixels of both sides
            near, far = (torch.where(confidence > 0, confidence, 0.0) * (u > focus_inverse if s else u <= focus_inverse)
                         for s in (1, 0))  # fmt: skip
            side = near if _box_sum(near, i, j, 15) > _box_sum(far, i, j, 15) else far
            expected = _box_sum(side * u, i, j, 15) / _box_sum(side, i, j, 15)
            assert float(filled[0, 0, i, j]) == pytest.approx(expected, rel=1e-12)
            assert float(filled[0, 0, i, j]) in (pytest.approx(0.8), pytest.approx(0.25))
    assert 0.3 < float(mixed[0, 0, 10, 7]) < 0.75  # one mean over both: on neither surface


def test_an_undecided_pixel_takes_its_decided_neighbours_side_where_its_blur_tells_the_sides_apart():
    """Far at 4 m (u 0.25, defocus 0.25 D from the focus at 2 m) decided; a weakly textured patch inside it left
    undecided, its minima on the wrong side at the mirrored depth; beside it, pixels near the focus left as they are."""
    focus_inverse, min_defocus = 0.5, 0.1
    u = torch.full((1, 1, 40, 40), 0.25, dtype=torch.float64)
    margin = torch.full_like(u, -0.6)  # the far side fits 60 % better
    confidence = torch.full_like(u, 0.3)
    u[..., 10:30, 10:30] = 0.75 + 0.01 * torch.arange(20, dtype=torch.float64)  # the mirror of 0.25 and around it
    margin[..., 10:30, 10:30] = 0.05  # undecided, the wrong side barely ahead
    u[..., 0:4, 0:4] = 0.55  # near the focus (defocus 0.05 D, under min_defocus): its own side kept
    margin[..., 0:4, 0:4] = 0.1
    moved = sides_from_neighbours(u, confidence, margin, focus_inverse, min_defocus, (0.0, 1.5))
    patch = (..., slice(10, 30), slice(10, 30))
    np.testing.assert_allclose(moved[patch].numpy(), (2 * focus_inverse - u[patch]).clamp_min(0.0).numpy(), atol=1e-12)
    untouched = torch.ones_like(u, dtype=torch.bool)
    untouched[patch] = False
    assert torch.equal(moved[untouched], u[untouched])
    # the patch's centre is 10 px from any decided pixel: only the second window (31 px) reaches them
    assert float(moved[0, 0, 20, 20]) == pytest.approx(0.25 - 0.1, abs=1e-12)


def test_over_both_sides_a_weakly_textured_blob_is_filled_from_decided_pixels_not_its_undecided_rim():
    """Far at 4 m (u 0.25) decided around a blob without texture (confidence 0) whose rim the bracket put in focus
    (u 0.49, the focus at 2 m: undecided, as confident as the rest). The blob is filled from the decided far pixels;
    counted as fully as the rest, the rim would have filled it near the focus."""
    u = torch.full((1, 1, 64, 64), 0.25, dtype=torch.float64)
    margin = torch.full_like(u, -0.6)
    confidence = torch.full_like(u, 0.5)
    u[..., 22:42, 22:42], margin[..., 22:42, 22:42] = 0.49, 0.0  # the rim, undecided
    u[..., 26:38, 26:38], confidence[..., 26:38, 26:38] = 3.0, 0.0  # the blob
    volume = CostVolumeResult(1.0 / u, u, confidence, 64, (0.8, math.inf), 0.0, side_margin=margin)
    filled, _ = cost_volume_depth(volume, 1, 1, 2.0, 1e-6)  # no median; no blur wide enough to take a side from
    assert float((filled[..., 22:42, 22:42] - 0.25).abs().max()) < 1e-9  # the rim too: filled from decided pixels
    counted_alike = fill_unconfident(volume.inverse_depth, confidence, focus_inverse=0.5)
    assert float(counted_alike[..., 26:38, 26:38].mean()) > 0.4
    assert torch.equal(filled[..., :10, :], u[..., :10, :])  # decided, trusted pixels as they were


def test_hypotheses_hold_every_kink_are_even_between_them_fine_enough_and_bounded():
    lenses = [PAPER_LENS.with_f_number(8.0), PAPER_LENS.with_f_number(4.0), PAPER_LENS.with_f_number(22.0)]
    hypotheses = inverse_depth_hypotheses(lenses, "far", None, None, step_px=0.5, psf=DiscPSF())
    u, breaks = hypotheses.inverse_depth, sorted(hypotheses.breaks)
    assert float(u[0]) == 0.0 and float(u[-1]) == pytest.approx(1 / PAPER_LENS.focus_distance_m)
    assert bool((torch.diff(u) > 0).all()) and breaks[0] == 0
    for lens in lenses:  # every kink of every kernel the residual uses (up to the limit) starts a piece
        k = lens.coc_scale_px
        for c in DiscPSF().kinks_px(min(k, KINK_LIMIT_PX)):
            kink = (1.0 - c / k) / PAPER_LENS.focus_distance_m
            assert any(abs(float(u[b]) - kink) < 1e-12 for b in breaks), (lens.f_number, c)
    for a, b in zip(breaks, [*breaks[1:], len(u) - 1], strict=True):
        assert b - a >= 2  # three hypotheses at least to a piece, evenly spaced
        assert torch.allclose(torch.diff(u[a : b + 1]), torch.full((b - a,), float(u[a + 1] - u[a]), dtype=u.dtype))
    coc = coc_diameter_px(1.0 / u[1:], lenses[1])  # the widest aperture's CoC moves by at most the step
    assert float(torch.diff(coc).abs().max()) <= 0.5 + 1e-9
    with pytest.raises(ValueError, match=r"holds nothing beyond the focus distance 0.8 m"):
        inverse_depth_hypotheses(lenses, "far", 0.3, 0.6)
    with pytest.raises(ValueError, match=r"holds nothing before the focus distance 0.8 m"):
        inverse_depth_hypotheses(lenses, "near", 1.0, 2.0)
    fine = inverse_depth_hypotheses(lenses, "far", None, None, step_px=0.01, psf=DiscPSF())  # too many: coarser,
    assert 200 < len(fine) <= 256  # every kink kept
    torch.testing.assert_close(fine.inverse_depth[sorted(fine.breaks)], u[breaks], rtol=0, atol=1e-12)


@pytest.mark.parametrize("aif_blur", ["model", "pinhole"])
def test_a_textured_plane_is_found_from_the_simulators_renders(aif_blur):
    image = texture(64, 80).astype(np.float64)
    depth = np.full((64, 80), 2.2)
    lenses = [PAPER_LENS.with_f_number(8.0), PAPER_LENS.with_f_number(4.0)]
    aif_lens = PAPER_LENS.with_f_number(22.0)
    aif = sim_render(image, depth, aif_lens) if aif_blur == "model" else image.astype(np.float32)
    blurred = [_tensor(sim_render(image, depth, lens)) for lens in lenses]
    result = cost_volume(_inputs(_tensor(aif), blurred, lenses, aif_lens if aif_blur == "model" else None))
    inner = result.depth_m[0, 0, 16:-16, 16:-16].numpy()
    # The exact two-frame residual and its interpolation between hypotheses: no bias, no locking to a hypothesis.
    assert np.median(inner) == pytest.approx(2.2, rel=1e-3)
    assert np.mean(np.abs(inner - 2.2) / 2.2 < 1e-3) > 0.95  # the raw per-pixel minimum, before any filtering
    assert result.depth_m.shape == (1, 1, 64, 80) and result.confidence.shape == (1, 1, 64, 80)
    assert 0.0 <= float(result.confidence.min()) and float(result.confidence.max()) <= 1.0


# A small sweep of the bias at the demo's pitch (f / fx = 50 mm / 525) and at the paper's 32 µm, on both sides of the
# focus distance, for the two brackets: where the widest frame's CoC is ≥ 1.5 px and differs from its value at
# infinity by ≥ 0.5 px (elsewhere depth is not identifiable), the median is within 0.3 % of the truth.
SWEEP = [
    (0.05 / 525, 0.8, "far", (1.3, 2.5, 4.0)),
    (32e-6, 0.8, "far", (0.95, 1.6, 3.0, 6.0)),
    (32e-6, 3.0, "near", (1.0, 1.6, 2.4)),
]


@pytest.mark.parametrize("bracket", [(8.0,), (8.0, 4.0)], ids=["f22+f8", "f22+f8+f4"])
@pytest.mark.parametrize(("pitch", "focus", "side", "depths"), SWEEP, ids=["demo-far", "32um-far", "32um-near"])
def test_fronto_parallel_planes_are_unbiased_wherever_depth_is_identifiable(bracket, pitch, focus, side, depths):
    image = texture(40, 56).astype(np.float64)
    lens = lambda n: ThinLens(0.05, focus, n, pitch)  # noqa: E731
    checked = 0
    for d in depths:
        widest = lens(min(bracket))
        c, c_infinity = float(coc_diameter_px(torch.tensor(d), widest)), widest.coc_scale_px
        if c < 1.5 or (side == "far" and c_infinity - c < 0.5):
            continue
        depth = np.full(image.shape[:2], d)
        aif = _tensor(sim_render(image, depth, lens(22.0)))
        frames = [_tensor(sim_render(image, depth, lens(n))) for n in bracket]
        result = cost_volume(_inputs(aif, frames, [lens(n) for n in bracket], lens(22.0), side=side))
        ratio = float(result.depth_m[0, 0, 12:-12, 12:-12].median()) / d
        assert ratio == pytest.approx(1.0, abs=3e-3), (d, c)
        checked += 1
    assert checked >= 2


def test_where_both_kernels_are_the_delta_a_frames_residual_is_the_images_difference_computed_once(monkeypatch):
    """Within a pixel of focus (every CoC under 1 px) both kernels are the delta, so a frame's residual is A − B at
    every such depth: the scorer transforms it once a frame and scales it by S_b·S_aif, bit for bit what a scorer
    that never saw it gives; a depth where a kernel blurs is transformed anew."""
    from depth_server.optics.cross_residual import CrossResidual
    from depth_server.solver.scorer import plan_scoring
    from depth_server.solver.volume_tiles import plan_tiles, tile_scorers

    rng = np.random.default_rng(2)
    focus = 2.0
    lenses = [ThinLens(0.05, focus, n, 6.41e-6) for n in (8.0, 4.0)]
    images = [_tensor(rng.uniform(0.1, 0.9, (24, 32, 3))) for _ in range(3)]
    inputs = _inputs(images[0], images[1:], lenses, ThinLens(0.05, focus, 22.0, 6.41e-6))
    plan = plan_scoring(inputs, 0.25)

    def scorer():
        return next(tile_scorers(inputs, plan, plan_tiles(24, 32, 0, None)))[1]

    calls = []
    transform = CrossResidual.__call__
    monkeypatch.setattr(CrossResidual, "__call__", lambda self, *a: calls.append(a[0]) or transform(self, *a))
    at = 1.0 / focus
    sharp = [torch.tensor([at * (1 + e)], dtype=torch.float64) for e in (0.0, 1e-3, -1e-3)]
    for lens in [*lenses, inputs.aif_lens]:
        assert float(coc_diameter_px(1.0 / sharp[1], lens)) < 1.0 and float(coc_diameter_px(1.0 / sharp[2], lens)) < 1.0
    kept = scorer()
    for u in sharp:
        fresh = scorer().scaled_residuals(u)
        for frame, (r, alone) in enumerate(zip(kept.scaled_residuals(u), fresh, strict=True)):
            assert torch.equal(r, alone)
            scale = float(r.flatten()[0] / (images[0] - images[1 + frame]).flatten()[0])
            torch.testing.assert_close(r, scale * (images[0] - images[1 + frame]), rtol=1e-5, atol=1e-6)
    assert len(calls) == 2 + 2 * len(sharp)  # the kept scorer once a frame, each fresh one once a frame
    calls.clear()
    kept.scaled_residuals(torch.tensor([at * 0.5], dtype=torch.float64))  # blurred: each frame transformed
    assert calls == [0, 1]


def test_should_stop_is_asked_before_every_hypothesis_and_stops_the_volume():
    image = texture(24, 32).astype(np.float64)
    depth = np.full((24, 32), 2.0)
    lens, aif_lens = PAPER_LENS.with_f_number(8.0), PAPER_LENS.with_f_number(22.0)
    inputs = _inputs(_tensor(sim_render(image, depth, aif_lens)), [_tensor(sim_render(image, depth, lens))], [lens],
                     aif_lens)  # fmt: skip
    asked = []
    finished = cost_volume(inputs, should_stop=lambda: asked.append(1) and False)
    assert len(asked) == finished.hypotheses
    asked.clear()
    with pytest.raises(Stopped, match=r"stopped at hypothesis 3 of"):
        cost_volume(inputs, should_stop=lambda: asked.append(1) or len(asked) > 3)


def test_a_slanted_plane_and_the_confidence_of_a_textureless_patch():
    image = texture(64, 96).astype(np.float64)
    image[:, :24] = 0.3  # no texture: no defocus cue
    depth = slanted_plane(64, 96, 1.4, 3.0).astype(np.float64)
    lens, aif_lens = PAPER_LENS.with_f_number(4.0), PAPER_LENS.with_f_number(22.0)
    aif, blurred = _tensor(sim_render(image, depth, aif_lens)), _tensor(sim_render(image, depth, lens))
    result = cost_volume(_inputs(aif, [blurred], [lens], aif_lens))
    estimate = result.depth_m[0, 0].numpy()
    textured = (slice(12, -12), slice(36, -12))
    ratio = estimate[textured] / depth[textured]
    assert np.median(ratio) == pytest.approx(1.0, abs=0.02)
    assert np.mean(np.abs(ratio - 1) < 0.05) > 0.8  # the raw per-pixel minimum, one blurred frame
    confidence = result.confidence[0, 0].numpy()
    assert confidence[12:-12, 2:12].mean() < 0.5 * confidence[textured].mean()


@pytest.mark.parametrize("band_rows", [256, 7, 13])  # the whole frame at once, and bands that cut the disc
def test_the_local_plane_keeps_a_plane_where_the_mask_cuts_its_box_and_is_a_least_squares_fit(band_rows, monkeypatch):
    monkeypatch.setattr(filters, "PLANE_ROWS", band_rows)
    h, w = 40, 52
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    plane = torch.from_numpy(0.5 + 0.004 * x - 0.003 * y)[None, None]
    mask = torch.from_numpy((x - 20) ** 2 + (y - 18) ** 2 < 15**2)[None, None]  # a disc: boxes cut at its rim
    assert float((local_plane(plane, mask, 11, ridge_px2=0.0) - plane)[mask].abs().max()) < 1e-9
    assert float((local_plane(plane, mask, 11) - plane)[mask].abs().max()) < 1e-5  # the ridge's pull on a cut box
    field = torch.rand(1, 1, h, w, dtype=torch.float64)
    fitted = local_plane(field, mask, 11, ridge_px2=0.0)
    for i, j in ((18, 20), (5, 20), (18, 33), (30, 28)):  # inside, and at the rim of the disc
        rows, cols = slice(max(i - 5, 0), i + 6), slice(max(j - 5, 0), j + 6)
        inside = mask[0, 0, rows, cols].numpy()
        design = np.stack([np.ones(inside.sum()), x[rows, cols][inside] - j, y[rows, cols][inside] - i], 1)
        coefficients, *_ = np.linalg.lstsq(design, field[0, 0, rows, cols].numpy()[inside], rcond=None)
        assert float(fitted[0, 0, i, j]) == pytest.approx(coefficients[0], abs=1e-9)
    monkeypatch.setattr(filters, "PLANE_ROWS", h)
    torch.testing.assert_close(fitted, local_plane(field, mask, 11, ridge_px2=0.0), rtol=0, atol=0, equal_nan=True)


def _plane_frames(d: float, h: int = 72, w: int = 88):
    image = texture(h, w).astype(np.float64)
    lens = lambda n: ThinLens(0.05, 0.8, n, 0.05 / 525)  # noqa: E731  the demo's pitch
    depth = np.full((h, w), d)
    return _inputs(_tensor(sim_render(image, depth, lens(22.0))), [_tensor(sim_render(image, depth, lens(8.0)))],
                   [lens(8.0)], lens(22.0))  # fmt: skip


def test_the_polish_moves_a_biased_plane_to_its_depth_and_leaves_the_rest_alone():
    # 2.5 m, f/22 + f/8 at the demo's pitch: the f/8 CoC is 0.025 px below a kink of the disc's rim, where per-pixel
    # minima gather. Start 1.5 % too near (a fifth of the polish's span); where the mask is off nothing moves.
    inputs = _plane_frames(2.5)
    start = torch.full((1, 1, 72, 88), 1.015 / 2.5)
    smooth = torch.ones_like(start, dtype=torch.bool)
    smooth[..., :, :8] = False
    polished = polish_inverse_depth(inputs, start, smooth, window=31, smooth_px=41)
    ratio = float((1.0 / polished[..., 12:-12, 20:-12]).median()) / 2.5
    assert ratio == pytest.approx(1.0, abs=3e-3), ratio
    assert torch.equal(polished[..., :8], start[..., :8])


def test_should_stop_reaches_the_polish():
    inputs = _plane_frames(2.0, 24, 32)
    start = torch.full((1, 1, 24, 32), 0.5)
    asked = []
    with pytest.raises(Stopped, match=r"stopped refining at hypothesis \d+ of"):
        polish_inverse_depth(inputs, start, torch.ones_like(start, dtype=torch.bool), window=9, smooth_px=11,
                             should_stop=lambda: asked.append(1) or True)  # fmt: skip
    assert len(asked) == 1  # before the first residual


@pytest.mark.parametrize("rows", [2, 3, 17, 300])
def test_the_lowest_sample_is_torchs_minimum_and_its_first_index(rows):
    rng = np.random.default_rng(rows)
    values = torch.from_numpy(rng.integers(0, 5, (rows, 4000)).astype(np.float32))  # many ties
    best, index = lowest_sample(values)
    want_best, want_index = values.min(dim=0)
    assert torch.equal(best, want_best) and torch.equal(index, want_index)
    assert bool((values[index, torch.arange(4000)] == best).all())  # the first row that holds it
    assert all(bool((values[:i, c] > best[c]).all()) for c, i in enumerate(index.tolist()[:200]))


def test_a_sampled_minimum_is_found_alike_in_blocks_of_pixels_and_by_a_parabola_through_the_lowest_sample(
    monkeypatch,
):
    t = torch.linspace(0.0, 2.0, 17, dtype=torch.float64)
    vertex = torch.linspace(-0.3, 2.3, 1000, dtype=torch.float64)  # inside, between samples, beyond both ends
    values = (1.0 + 3.0 * (t[:, None] - vertex[None]) ** 2).float()  # a parabola a pixel, least 1 at its vertex
    whole_value, whole_where = refine_sampled(values, t)
    inside = (vertex > 0.2) & (vertex < 1.8)
    assert torch.allclose(whole_where[inside], vertex[inside], atol=1e-5)
    assert torch.allclose(whole_value[inside], torch.ones(int(inside.sum())), atol=1e-5)
    assert torch.equal(whole_where[vertex < 0], torch.zeros(int((vertex < 0).sum()), dtype=torch.float64))
    monkeypatch.setattr(scorer, "SAMPLES_BYTES", 17 * 4 * 64)  # blocks of 64 pixels, the last one short
    monkeypatch.setattr(scorer, "SAMPLES_WHOLE_BYTES", 0)
    assert len(scorer.sample_blocks(17, 1000)) == 16
    value, where = refine_sampled(values, t)
    assert torch.equal(value, whole_value) and torch.equal(where, whole_where)


def test_each_pixel_takes_the_window_nearby_that_fits_best_and_one_further_only_where_it_fits_clearly_better():
    """Against a loop: the lowest cost within SHIFT_PX of each pixel (a square, the frame's edge cut off), replaced
    by the lowest within FAR_SHIFT_PX where that one is under 1 − FAR_SHIFT_GAIN of it; every field follows."""
    rng = np.random.default_rng(5)
    h, w = 23, 31
    lowest = rng.uniform(0.5, 1.0, (h, w))
    lowest[rng.random((h, w)) < 0.05] = 0.1  # a few clearly better windows, as beside a depth edge
    field = rng.normal(size=(h, w))
    got_lowest, got_field = cost_volume_module._best_of_shifted_windows(
        torch.from_numpy(lowest)[None, None], torch.from_numpy(field)[None, None]
    )

    def best_within(y: int, x: int, reach: int) -> tuple[int, int]:
        rows, cols = range(max(0, y - reach), min(h, y + reach + 1)), range(max(0, x - reach), min(w, x + reach + 1))
        return min(((r, c) for r in rows for c in cols), key=lambda rc: lowest[rc])

    taken_further = 0
    for y in range(h):
        for x in range(w):
            near = best_within(y, x, cost_volume_module.SHIFT_PX)
            further = best_within(y, x, cost_volume_module.FAR_SHIFT_PX)
            pick = further if lowest[further] < (1 - cost_volume_module.FAR_SHIFT_GAIN) * lowest[near] else near
            taken_further += pick != near
            assert got_lowest[0, 0, y, x] == lowest[pick] and got_field[0, 0, y, x] == field[pick]
    assert taken_further > 0  # the rule's second half was exercised
