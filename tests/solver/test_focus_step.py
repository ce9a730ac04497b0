"""Both sides of focus: the hypotheses over both, the focus step fitted from the images, the side map, against a
scene rendered by the simulator's own defocus with a frame focused elsewhere."""

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from capture_agent.sim.optics import render_defocus as sim_render
from defocus_common.errors import InputError
from defocus_common.lens import ThinLens
from defocus_common.solve_options import SolveOptions
from depth_server.optics import DiscPSF
from depth_server.prior import SmoothDepthPrior
from depth_server.solver.cost_volume import cost_volume
from depth_server.solver.focus_step import (
    SIDE_FAR,
    SIDE_NEAR,
    SIDE_UNDECIDED,
    coc_per_diopter_px,
    fit_focus_step,
    side_map,
    stepped_lens,
)
from depth_server.solver.folded_volume import FOCUS_BAND_PX, costs_at, folded_cost_volume, mirrored_costs
from depth_server.solver.frames import BlurredFrame, DefocusInputs
from depth_server.solver.hypotheses import coc_slope_px, inverse_depth_hypotheses, resolved_side
from depth_server.solver.solve import solve
from depth_server.solver.stepped_table import SteppedCosts
from depth_server.solver.straddle import IN_FOCUS_PX, straddle_warning
from tests.support.scenes import texture

FOCUS_M, PITCH_M, STEP_D = 2.3, 32e-6, 0.2
NEAR_M, FAR_M = 1.2, 6.0  # the volumes' range: fewer hypotheses than the default's F/3 to infinity


def _lens(f_number: float, focus_m: float = FOCUS_M) -> ThinLens:
    return ThinLens(0.05, focus_m, f_number, PITCH_M)


def _tensor(image: np.ndarray, rng: np.random.Generator) -> torch.Tensor:
    noisy = image + rng.normal(0.0, 0.002, image.shape)
    return torch.from_numpy(np.ascontiguousarray(noisy, dtype=np.float32)).permute(2, 0, 1)[None]


@pytest.fixture(scope="module")
def straddling():
    """A step 1.5 | 3.5 m focused at 2.3 m (f/22 AIF, f/8 and f/4), and f/4 again focused STEP_D diopters nearer."""
    rng = np.random.default_rng(3)
    sharp = texture(64, 96)
    depth = np.where(np.arange(96)[None, :] < 48, 1.5, 3.5).repeat(64, 0).astype(np.float32)
    aif = _tensor(sim_render(sharp, depth, _lens(22.0)), rng)
    frames = [BlurredFrame(_tensor(sim_render(sharp, depth, _lens(n)), rng), _lens(n)) for n in (8.0, 4.0)]
    moved = stepped_lens(_lens(4.0), FOCUS_M, STEP_D)
    stepped = BlurredFrame(_tensor(sim_render(sharp, depth, moved), rng), _lens(4.0), focus_step="near")
    return aif, frames, stepped, depth


def test_both_sides_hold_each_lens_zero_and_kinks_on_either_side():
    bracket = [_lens(22.0), _lens(8.0), _lens(4.0)]
    moved = stepped_lens(_lens(4.0), FOCUS_M, STEP_D)
    psf = DiscPSF()
    both = inverse_depth_hypotheses([*bracket, moved], "both", None, None, psf=psf)
    u = both.inverse_depth.numpy()
    assert np.all(np.diff(u) > 0)
    assert u[0] == 0.0 and u[-1] == pytest.approx(3.0 / FOCUS_M)
    for lens in (*bracket, moved):
        k, at = lens.coc_scale_px, lens.focus_distance_m
        expected = [1.0 / at] + [(1.0 + sign * c / k) / at for c in psf.kinks_px(8.0) for sign in (-1, 1)]
        for value in expected:
            if 0.0 < value < 3.0 / FOCUS_M:
                index = int(np.argmin(np.abs(u - value)))
                assert u[index] == pytest.approx(value, rel=1e-12) and index in both.breaks
    # one side is what it was: nothing of the other side, the focus distance at its end
    far = inverse_depth_hypotheses(bracket, "far", None, None, psf=psf).inverse_depth.numpy()
    assert far[-1] == pytest.approx(1.0 / FOCUS_M) and far[0] == 0.0
    assert resolved_side("auto", True) == "both" and resolved_side("auto", False) == "far"
    assert resolved_side("near", True) == "near"


def test_side_map_marks_only_what_the_costs_decided():
    depth = torch.tensor([1.0, 1.0, 3.0, 3.0, 3.0]).reshape(1, 1, 1, 5)
    margin = torch.tensor([0.5, 0.05, -0.5, 0.5, -0.1]).reshape(1, 1, 1, 5)
    codes = side_map(depth, margin, 2.0).flatten().tolist()
    assert codes == [SIDE_NEAR, SIDE_UNDECIDED, SIDE_FAR, SIDE_UNDECIDED, SIDE_UNDECIDED]


def test_the_step_is_fitted_and_each_side_decided(straddling):
    aif, frames, stepped, depth = straddling
    h, w = depth.shape
    options = SolveOptions(dfd_near_m=NEAR_M, dfd_far_m=FAR_M)
    result = solve(aif, [*frames, stepped], SmoothDepthPrior(h, w), options, aif_lens=_lens(22.0))
    fit = result.prior["focus_step"]
    assert fit["direction"] == "near" and fit["diopters"] == pytest.approx(STEP_D, rel=0.01)
    assert fit["focus_distance_m"] == pytest.approx(1.0 / (1.0 / FOCUS_M + STEP_D), rel=0.005)
    assert fit["coc_step_px"] == pytest.approx(coc_per_diopter_px(_lens(4.0)) * STEP_D, rel=0.01)
    assert fit["lone_side"] is None  # the far half's confidence is a fiftieth of the near half's: both still count
    inner = (slice(6, -6), slice(6, 40)), (slice(6, -6), slice(56, -6))  # away from the step and the border
    for (rows, cols), code in zip(inner, (SIDE_NEAR, SIDE_FAR), strict=True):
        side = result.side[rows, cols]
        assert np.mean(side == code) >= 0.75
        assert np.mean(side == (SIDE_FAR if code == SIDE_NEAR else SIDE_NEAR)) <= 0.01
    abs_rel = np.mean(np.abs(result.depth_m - depth)[6:-6, 6:-6] / depth[6:-6, 6:-6])
    far_only = solve(aif, frames, SmoothDepthPrior(h, w), replace(options, side="far"), aif_lens=_lens(22.0))
    folded = np.mean(np.abs(far_only.depth_m - depth)[6:-6, 6:-6] / depth[6:-6, 6:-6])
    assert abs_rel < 0.05 < folded and far_only.side is None


def test_the_bracket_fits_mirrored_depths_alike_and_the_grids_cost_is_lowest_at_the_true_step(straddling):
    """The grid's objective: each pixel at the two depths 1/F ± m its bracket allows. The bracket's cost is the same
    at both (one focus distance: the same CoCs), so only the stepped frame tells them apart; the objective's lowest
    point over the fit's grid lies within the bracket the golden-section search then runs in."""
    from depth_server.solver.focus_step import (
        BRACKET_STEPS,
        GRID,
        STEP_RANGE_PX,
        _defocus_band,
        _log_mean,
        _lowest_joint_cost,
    )

    aif, frames, stepped, _ = straddling
    inputs = DefocusInputs(aif, (*frames, stepped), _lens(22.0), "both", NEAR_M, FAR_M)
    band = _defocus_band(inputs)
    (near, far), joint = mirrored_costs(inputs, band.volume, band.bracket, 7)
    np.testing.assert_allclose(near + far, 2.0 / FOCUS_M, rtol=1e-12)
    bracket = replace(inputs, frames=tuple(frames), side="both")
    both = torch.isfinite(joint).all(dim=0, keepdim=True).double()
    valid = F.avg_pool2d(both, 7, stride=1, padding=3) > 1 - 1e-9  # a box of pixels whose mirror is in the range
    mirrored = costs_at(bracket, far[None], 7)  # the far-side depths, scored over both sides' hypotheses
    assert valid.float().mean() > 0.5
    np.testing.assert_allclose(mirrored[valid].numpy(), band.bracket[valid].numpy(), rtol=2e-3, atol=1e-9)
    near_m, far_m = band.range_m
    assert NEAR_M <= near_m < 1.5 and 3.5 < far_m <= FAR_M  # the defocus of 1.5 m and 3.5 m, either side

    scored = SteppedCosts(inputs, band.mirrored, 7)

    def cost(delta: float) -> float:
        lens = stepped_lens(stepped.lens, FOCUS_M, delta)
        return _log_mean(_lowest_joint_cost(band, scored.costs(lens), inputs.stepped_share))

    # the fit's grid (over STEP_RANGE_PX of the stepped CoC): its lowest point lies within the search's bracket
    per_diopter = coc_per_diopter_px(_lens(4.0))
    lo, hi = (math.log(px / per_diopter) for px in STEP_RANGE_PX)
    grid = [math.exp(lo + (hi - lo) * i / (GRID - 1)) for i in range(GRID)]
    values = [cost(delta) for delta in grid]
    best = min(range(GRID), key=values.__getitem__)
    assert grid[max(best - BRACKET_STEPS, 0)] < STEP_D < grid[min(best + BRACKET_STEPS, GRID - 1)]
    assert values[-1] > values[best] + math.log(3.0)  # a step far beyond the true one fits far worse


def test_a_frames_costs_at_given_depths_are_zero_at_the_true_depth_and_the_same_by_tiles(monkeypatch):
    """The cross residual is exact: on a noiseless plane the cost at its own depth is nought beside the cost a
    hypothesis step away. Tiles each compute their own residuals: the same costs as the whole frame at once."""
    import depth_server.solver.polish as polish

    sharp = texture(48, 64)
    depth = np.full((48, 64), 3.0, np.float32)
    image = lambda lens: torch.from_numpy(np.ascontiguousarray(sim_render(sharp, depth, lens), np.float32))  # noqa: E731
    frame = BlurredFrame(image(_lens(4.0)).permute(2, 0, 1)[None], _lens(4.0))
    inputs = DefocusInputs(image(_lens(22.0)).permute(2, 0, 1)[None], (frame,), _lens(22.0), "far", NEAR_M, FAR_M)
    targets = torch.tensor([1 / 3.0, 1 / 3.0 + 0.02, 1 / 3.0 - 0.02], dtype=torch.float64)
    targets = targets.reshape(3, 1, 1, 1).expand(3, 1, 48, 64).contiguous()
    whole = costs_at(inputs, targets, 7)
    inner = (..., slice(12, -12), slice(12, -12))  # light from beyond the edge is not in the scatter model's frame
    assert whole.shape == (3, 1, 48, 64)
    assert float(whole[0][inner].max()) < 0.02 * float(whole[1:][inner].min())
    monkeypatch.setattr(polish, "POLISH_TILE_PX", 20)
    np.testing.assert_allclose(costs_at(inputs, targets, 7).numpy(), whole.numpy(), rtol=1e-4, atol=1e-9)


def test_the_folded_volume_mirrors_the_brackets_defocus_and_takes_the_side_the_stepped_frame_fits(straddling):
    """Beyond the band around the focus a pixel's defocus |u − 1/F| is the bracket's own one-sided volume's, on
    the side its stepped frame fits; inside it, the volume of all the frames. Each half of the step lies on its true
    side, and where the full volume over both sides decides a side, the folded one decides the same."""
    aif, frames, stepped, _ = straddling
    moved = replace(stepped, lens=stepped_lens(stepped.lens, FOCUS_M, STEP_D))
    inputs = DefocusInputs(aif, (*frames, moved), _lens(22.0), "both", NEAR_M, FAR_M)
    folded = folded_cost_volume(inputs)
    at = 1.0 / FOCUS_M
    widest = max(1.0 / NEAR_M - at, at - 1.0 / FAR_M)
    bracket = replace(inputs, frames=tuple(frames), side="near", near_m=1.0 / (at + widest), far_m=None)
    one_side = cost_volume(bracket).inverse_depth - at
    defocus = (folded.inverse_depth - at).abs()
    band = FOCUS_BAND_PX / coc_slope_px(bracket.lenses)
    beyond = defocus > band * 1.01  # the band's volume holds no such depth: the bracket's volume gave it
    assert beyond.float().mean() > 0.5
    torch.testing.assert_close(defocus[beyond], one_side[beyond], rtol=1e-5, atol=1e-7)
    u = folded.inverse_depth[0, 0].numpy()
    assert np.mean(u[6:-6, 6:40] > at) > 0.97 and np.mean(u[6:-6, 56:-6] < at) > 0.97
    full = cost_volume(inputs)
    decided = (folded.side_margin.abs() > 0.2) & (full.side_margin.abs() > 0.2)
    assert decided.float().mean() > 0.5
    agree = (folded.side_margin[decided] > 0) == (full.side_margin[decided] > 0)
    assert agree.float().mean() > 0.99
    assert folded.bounds_m == (NEAR_M, FAR_M) and folded.side_margin.abs().max() <= 1.0
    with pytest.raises(ValueError, match="one focus-stepped frame"):
        folded_cost_volume(replace(inputs, frames=tuple(frames)))


def test_the_edge_of_the_frame_does_not_say_a_scene_holds_both_sides():
    """Within its widest blur of the frame's edge a frame holds light from beyond it, which the model has not: a scene
    wholly beyond the focus found near there is still one-sided."""
    from depth_server.solver.cost_volume import CostVolumeResult
    from depth_server.solver.focus_step import lone_side, seen_range_m

    h, w, edge = 60, 80, 5
    inverse = torch.full((1, 1, h, w), 1.0 / 4.0, dtype=torch.float64)  # 4 m, beyond the focus at 2.3 m
    inverse[..., :3, :] = inverse[..., :, -2:] = 1.0 / 1.2  # a rim found near
    confidence = torch.rand((1, 1, h, w), generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    volume = CostVolumeResult(1.0 / inverse, inverse, confidence, 64, (0.8, math.inf), 0.0)
    image = torch.zeros((1, 3, h, w))
    inputs = DefocusInputs(
        image, (BlurredFrame(image, _lens(8.0)), BlurredFrame(image, _lens(4.0))), _lens(22.0), "both"
    )
    assert lone_side(volume, inputs) is None  # the rim is more than LONE_SHARE of the confident pixels
    assert lone_side(volume, inputs, edge) == "far"
    assert seen_range_m(volume, inputs)[0] < 1.2 < seen_range_m(volume, inputs, edge)[0]


def test_the_depth_range_holds_a_part_of_the_scene_whose_mirror_keeps_its_confidence_low():
    """Over both sides a pixel whose mirror fits nearly as well has a low confidence, and a whole part of the scene
    can share it (a slant's near end): the range is read from the pixels the depth map trusts, not from the more
    confident half; the least confident tenth (a textureless patch's arbitrary depths) still stays out."""
    from depth_server.solver.cost_volume import CostVolumeResult
    from depth_server.solver.focus_step import seen_range_m

    h, w = 60, 80
    rng = torch.Generator().manual_seed(1)
    part = torch.rand((1, 1, h, w), generator=rng, dtype=torch.float64)
    inverse = torch.where(part < 0.25, 1.0 / 1.4, 1.0 / 4.0)  # a quarter at 1.4 m, the rest at 4 m
    confidence = torch.where(part < 0.25, 0.3 + 0.15 * part, 0.5 + 0.5 * part)
    inverse[part > 0.95], confidence[part > 0.95] = 1.0 / 0.5, 0.01  # and a twentieth found at 0.5 m, unconfident
    volume = CostVolumeResult(1.0 / inverse, inverse, confidence, 64, (0.8, math.inf), 0.0)
    image = torch.zeros((1, 3, h, w))
    inputs = DefocusInputs(
        image, (BlurredFrame(image, _lens(8.0)), BlurredFrame(image, _lens(4.0))), _lens(22.0), "both"
    )
    near_m, far_m = seen_range_m(volume, inputs)
    assert 1.0 < near_m < 1.4 and far_m > 4.0


def test_the_range_of_a_coarser_overview_is_widened_by_a_share_of_its_own_pixels(straddling, monkeypatch):
    """The whole image's volume is off by a share of its own CoC: the coarser it is against the working resolution,
    the wider the margin in working pixels (OVERVIEW_MARGIN_PX of its own, RANGE_MARGIN_PX at least)."""
    from depth_server.solver import focus_step

    aif, frames, stepped, _ = straddling
    inputs = DefocusInputs(aif, (*frames, stepped), _lens(22.0), "both", None, FAR_M)
    monkeypatch.setattr(focus_step, "OVERVIEW_SHORT_PX", 10)  # 64 px: the overview at a sixth of the resolution
    wide = fit_focus_step(inputs)
    monkeypatch.setattr(focus_step, "OVERVIEW_MARGIN_PX", 0.0)
    narrow = fit_focus_step(inputs)
    assert wide.diopters == narrow.diopters
    extra_px = 6 * 0.75 - focus_step.RANGE_MARGIN_PX
    widest = max(coc_per_diopter_px(f.lens) for f in frames)
    assert 1.0 / wide.depth_range_m[0] - 1.0 / narrow.depth_range_m[0] == pytest.approx(extra_px / widest, rel=1e-9)


def test_the_polish_keeps_each_side_of_the_focus_to_itself(straddling):
    """Over both sides the polish fits its local planes and scale factors to each side's pixels apart: a plane through
    a step across the focus would carry the near side's depth into the far one."""
    from depth_server.solver.polish import polish_inverse_depth

    aif, frames, stepped, depth = straddling
    moved = replace(stepped, lens=stepped_lens(stepped.lens, FOCUS_M, STEP_D))
    inputs = DefocusInputs(aif, (*frames, moved), _lens(22.0), "both", NEAR_M, FAR_M)
    truth = torch.from_numpy(1.0 / depth)[None, None]
    everywhere = torch.ones_like(truth, dtype=torch.bool)
    polished = polish_inverse_depth(inputs, truth, everywhere, window=31, smooth_px=1)[0, 0].numpy()
    rows, reach = slice(4, -4), 4  # the final median is taken at every 4th pixel and interpolated
    assert np.all(polished[rows, : 48 - reach] > 1.0 / FOCUS_M) and np.all(polished[rows, 48 + reach :] < 1.0 / FOCUS_M)
    error = np.abs(1.0 / polished - depth) / depth
    assert np.median(error[rows, 4:-4]) < 0.01


def test_the_polish_scores_the_stepped_frame_near_the_focus_and_the_bracket_alone_beyond(straddling):
    """Within POLISH_STEPPED_BAND_PX of the focus a pixel's polish cost is all the frames' (each by its weight), beyond
    it the bracket's alone: against :func:`costs_at` of all the frames and of the bracket alone at the same depths
    (a window of one pixel), and 0 where it is not asked."""
    from depth_server.solver.polish import POLISH_STEPPED_BAND_PX, polish_costs

    aif, frames, stepped, _ = straddling
    moved = replace(stepped, lens=stepped_lens(stepped.lens, FOCUS_M, STEP_D))
    inputs = DefocusInputs(aif, (*frames, moved), _lens(22.0), "both", NEAR_M, FAR_M)
    at, slope = 1.0 / FOCUS_M, coc_slope_px([f.lens for f in frames])
    base = torch.linspace(1.0 / NEAR_M - 0.1, 1.0 / FAR_M + 0.1, 96, dtype=torch.float64).expand(1, 1, 64, 96)
    offsets = torch.tensor([-0.05, 0.0, 0.05], dtype=torch.float64)
    where = torch.ones_like(base, dtype=torch.bool)
    where[..., :8, :] = False
    cost = polish_costs(inputs, base, offsets, where)
    targets = base * (1.0 + offsets).reshape(-1, 1, 1, 1)
    joint, bracket = costs_at(inputs, targets, 1), costs_at(replace(inputs, frames=tuple(frames)), targets, 1)
    close = ((base - at).abs() * slope <= POLISH_STEPPED_BAND_PX).expand_as(cost)
    assert 0.1 < close.double().mean() < 0.9
    scored = where.expand_as(cost)
    torch.testing.assert_close(cost[close & scored], joint[close & scored], rtol=2e-3, atol=1e-9)
    torch.testing.assert_close(cost[~close & scored], bracket[~close & scored], rtol=2e-3, atol=1e-9)
    assert float((joint - bracket)[close & scored].abs().mean()) > 0.05 * float(bracket[close & scored].mean())
    assert not cost[~scored].any()


def test_a_far_step_is_fitted_with_its_sign():
    rng = np.random.default_rng(4)
    sharp = texture(64, 64)
    depth = np.tile(np.linspace(1.4, 4.0, 64, dtype=np.float32), (64, 1))
    moved = stepped_lens(_lens(4.0), FOCUS_M, -0.15)
    inputs = DefocusInputs(
        _tensor(sim_render(sharp, depth, _lens(22.0)), rng),
        (BlurredFrame(_tensor(sim_render(sharp, depth, _lens(4.0)), rng), _lens(4.0)),
         BlurredFrame(_tensor(sim_render(sharp, depth, moved), rng), _lens(4.0), focus_step="far")),
        _lens(22.0), "both", NEAR_M, FAR_M,
    )  # fmt: skip
    fit = fit_focus_step(inputs)
    assert fit.diopters == pytest.approx(-0.15, rel=0.05) and fit.focus_distance_m > FOCUS_M


def test_the_solve_refuses_frames_it_cannot_place(straddling):
    aif, frames, stepped, _ = straddling
    prior = SmoothDepthPrior(*aif.shape[-2:])
    with pytest.raises(InputError, match="one focus-stepped frame"):
        solve(aif, [*frames, stepped, stepped], prior, aif_lens=_lens(22.0))
    with pytest.raises(InputError, match=r"frames\[0\] must be a frame of the bracket"):
        solve(aif, [stepped, *frames], prior, aif_lens=_lens(22.0))
    with pytest.raises(InputError, match="focus_step must be one of"):
        fit_focus_step(DefocusInputs(aif, (frames[0], BlurredFrame(stepped.image, stepped.lens, focus_step="up")),
                                     _lens(22.0), "both"))  # fmt: skip
    with pytest.raises(InputError, match="leaves no focus distance"):
        stepped_lens(_lens(4.0), FOCUS_M, 1.0 / 0.05)
    assert math.isclose(stepped_lens(_lens(4.0), FOCUS_M, 0.0).focus_distance_m, FOCUS_M)


def _folded(depth: np.ndarray, focus_m: float) -> np.ndarray:
    """What a far-side solve makes of ``depth``: a point in front of the focus plane goes where its blur would be
    behind it, 1/d' = 2/F − 1/d."""
    return np.where(depth < focus_m, 1.0 / (2.0 / focus_m - 1.0 / depth), depth).astype(np.float32)


def test_a_fold_is_read_from_the_depth_where_the_scene_crosses_the_focus():
    sharp = torch.from_numpy(texture(64, 96)).permute(2, 0, 1)[None]
    bracket = [BlurredFrame(sharp, _lens(n, 2.2)) for n in (8.0, 4.0)]
    crossing = _folded(np.tile(np.linspace(1.2, 5.0, 96, dtype=np.float32), (64, 1)), 2.2)
    warning = straddle_warning(torch.from_numpy(crossing)[None, None], sharp, bracket, "far")
    assert warning is not None and warning.startswith("the scene probably straddles the focus distance 2.2 m: ")
    assert "folded onto the far side" in warning and "capture --focus-step near:2" in warning
    in_focus = _lens(4.0, 2.2).coc_scale_px * np.abs(1.0 - 2.2 / crossing) < IN_FOCUS_PX
    share = int(warning.split(": ")[1].split("%")[0]) / 100
    assert share == pytest.approx(in_focus.mean(), abs=0.05)  # the band, wherever it has texture
    # one-sided: the slant starts at the focus distance (in focus at the left edge only), or never reaches it
    for start in (2.2, 2.6):
        behind = np.tile(np.linspace(start, 5.0, 96, dtype=np.float32), (64, 1))
        assert straddle_warning(torch.from_numpy(behind)[None, None], sharp, bracket, "far") is None
    flat = torch.full_like(sharp, 0.4)  # no texture: blur says nothing, nor does the warning
    assert straddle_warning(torch.from_numpy(crossing)[None, None], flat, bracket, "far") is None
    # a depth "in focus" where the widest frame is blurred everywhere is a failed solve, not a fold
    smeared = [BlurredFrame(F.avg_pool2d(sharp, 9, stride=1, padding=4, count_include_pad=False), f.lens)
               for f in bracket]  # fmt: skip
    assert straddle_warning(torch.from_numpy(crossing)[None, None], sharp, smeared, "far") is None


def test_a_solve_without_a_stepped_frame_warns_of_a_scene_that_crosses_the_focus():
    rng = np.random.default_rng(5)
    sharp = texture(64, 96)
    depth = np.tile(np.linspace(1.2, 5.0, 96, dtype=np.float32), (64, 1))

    def frame(optics: ThinLens) -> torch.Tensor:
        return _tensor(sim_render(sharp, depth, optics), rng)

    aif, lenses = frame(_lens(22.0, 2.2)), [_lens(n, 2.2) for n in (8.0, 4.0)]
    bracket = [BlurredFrame(frame(lens), lens) for lens in lenses]
    options = SolveOptions(dfd_near_m=NEAR_M, dfd_far_m=FAR_M)
    alone = solve(aif, bracket, SmoothDepthPrior(64, 96), options, aif_lens=_lens(22.0, 2.2))
    assert len(alone.warnings) == 1 and "probably straddles the focus distance 2.2 m" in alone.warnings[0]
    stepped = BlurredFrame(frame(stepped_lens(lenses[1], 2.2, STEP_D)), lenses[1], focus_step="near")
    told = solve(aif, [*bracket, stepped], SmoothDepthPrior(64, 96), options, aif_lens=_lens(22.0, 2.2))
    assert told.warnings == []


def test_a_scene_on_one_side_is_solved_from_the_bracket_and_a_given_side_leaves_the_frame_out():
    rng = np.random.default_rng(6)
    sharp = texture(64, 96)
    depth = np.tile(np.linspace(3.0, 6.0, 96, dtype=np.float32), (64, 1))  # all beyond the focus at 2.3 m

    def frame(optics: ThinLens) -> torch.Tensor:
        return _tensor(sim_render(sharp, depth, optics), rng)

    aif, bracket = frame(_lens(22.0)), [BlurredFrame(frame(_lens(n)), _lens(n)) for n in (8.0, 4.0)]
    stepped = BlurredFrame(frame(stepped_lens(_lens(4.0), FOCUS_M, STEP_D)), _lens(4.0), focus_step="near")
    prior = SmoothDepthPrior(64, 96)
    alone = solve(aif, bracket, prior, SolveOptions(side="far"), aif_lens=_lens(22.0))
    auto = solve(aif, [*bracket, stepped], prior, SolveOptions(), aif_lens=_lens(22.0))
    assert auto.prior["focus_step"]["lone_side"] == "far"
    assert set(np.unique(auto.side)) <= {SIDE_FAR, SIDE_UNDECIDED} and np.mean(auto.side == SIDE_FAR) > 0.99
    assert "solved from the bracket alone, on the far side" in auto.notes[0]
    error = [np.mean(np.abs(r.depth_m - depth)[6:-6, 6:-6] / depth[6:-6, 6:-6]) for r in (alone, auto)]
    assert error[1] == pytest.approx(error[0], rel=0.02)  # the frame told the side and cost nothing
    forced = solve(aif, [*bracket, stepped], prior, SolveOptions(side="far"), aif_lens=_lens(22.0))
    np.testing.assert_array_equal(forced.depth_m, alone.depth_m)
    assert forced.side is None and "focus_step" not in forced.prior
    assert "the focus-stepped frame was left out: --side far gives the side" in " ".join(forced.notes)


def test_a_plane_fits_two_steps_and_the_bodys_recorded_focus_picks_its_own():
    """One depth fits the true step and its mirror's (the plane in front of the focus, another step): the focus
    distance the body recorded, however coarse, bounds the search to the true one."""
    from depth_server.solver.focus_step import hinted_diopters

    rng = np.random.default_rng(7)
    sharp = texture(64, 96)
    depth = np.full((64, 96), 1.6, np.float32)
    focus, step = 0.8, 1.0  # at 95 µm: the stepped frame's CoC moves 7 px
    lens = [ThinLens(0.05, focus, n, 95e-6) for n in (22.0, 8.0, 4.0)]
    moved = stepped_lens(lens[2], focus, step)
    images = [_tensor(sim_render(sharp, depth, optics), rng) for optics in (*lens, moved)]
    frames = (BlurredFrame(images[1], lens[1]), BlurredFrame(images[2], lens[2]))
    coarse = 1.0 / (1.0 / moved.focus_distance_m * 1.3)  # a body's reading, 30 % off in diopters
    stepped = BlurredFrame(images[3], lens[2], focus_step="near", focus_hint_m=coarse)
    assert hinted_diopters(stepped, focus) == pytest.approx(1.3 / moved.focus_distance_m - 1.0 / focus)
    hinted = fit_focus_step(DefocusInputs(images[0], (*frames, stepped), lens[0], "both"))
    assert hinted.diopters == pytest.approx(step, rel=0.05)
    assert stepped_lens(lens[2], focus, hinted.diopters).focus_distance_m == pytest.approx(moved.focus_distance_m,
                                                                                          rel=0.02)  # fmt: skip


@pytest.mark.parametrize(("exif", "expected"), [({"focus_distance_m": 1.65}, 1.65), ({"focus_distance_m": None}, None),
                                                ({"focus_distance_m": "1.6"}, None), ({"focus_distance_m": -2}, None),
                                                ({"focus_distance_m": float("nan")}, None),
                                                ({"focus_distance_m": True}, None), ("not a dict", None)])  # fmt: skip
def test_the_recorded_focus_is_read_from_the_capture_record_and_nothing_else(exif, expected):
    from depth_server.solver.scene_solve import recorded_focus_m

    frames = [{"file": "blurred_f4.npy", "exif": {"focus_distance_m": 9}}, {"file": "focus_step_f4.npy", "exif": exif}]
    assert recorded_focus_m({"capture": {"frames": frames}}, "focus_step_f4.npy") == expected
    for extra in ({}, {"capture": []}, {"capture": {"frames": "x"}}, {"capture": {"frames": [7, None]}}):
        assert recorded_focus_m(extra, "focus_step_f4.npy") is None
