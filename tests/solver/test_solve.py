import math
import os
import sys

import numpy as np
import pytest
import torch

from defocus_common.errors import InputError
from defocus_common.solve_options import COST_VOLUME_STAGE, ITERATIONS_STAGE, SolveOptions, SolveRequest, select_blurred
from depth_server.prior import SmoothDepthPrior
from depth_server.prior.marigold import MarigoldLCMPrior, load_marigold
from depth_server.solver.frames import BlurredFrame
from depth_server.solver.scene_solve import solve_scene
from depth_server.solver.solve import solve
from tests.support.scenes import LENS, blur, make_scene, slanted_plane, texture
from tests.support.tiny_marigold import build_tiny_marigold

TORCH_DIR = os.path.dirname(torch.__file__)


class OraclePrior:
    """The true depth, normalised to [0, 1]: isolates the affine scale recovery."""

    name = "oracle"
    affine = True

    def __init__(self, depth_m: np.ndarray) -> None:
        d = torch.from_numpy(depth_m)[None, None]
        self.relative = (d - d.min()) / (d.max() - d.min())

    def param_groups(self, fix_latent):
        return []

    def relative_depth(self):
        return self.relative

    def regulariser(self):
        return torch.zeros(())

    def project(self):
        pass

    def describe(self):
        return {"prior": self.name}


def _tensor(image):
    return torch.from_numpy(image).permute(2, 0, 1)[None]


@pytest.mark.slow
def test_textured_fronto_parallel_plane_is_recovered_by_defocus_alone():
    # The paper's texture-coupling case: a real photo on a plane at 1.6 m, blurred at f/8 (paper RMSE 0.01 m).
    aif = texture(240, 320)
    depth = np.full((240, 320), 1.6, dtype=np.float32)
    frames = [BlurredFrame(_tensor(blur(aif, depth, 8.0)), LENS.at(8.0))]
    result = solve(_tensor(aif), frames, SmoothDepthPrior(240, 320), SolveOptions())
    rmse = float(np.sqrt(np.mean((result.depth_m[8:-8, 8:-8] - 1.6) ** 2)))
    assert rmse <= 0.002, rmse
    assert result.alpha is None and result.iterations_run == 0  # the cost volume alone, unless dfd_refine
    assert result.prior["cost_volume"]["hypotheses"] >= 16
    assert result.depth_m.shape == (240, 320) and result.depth_m.dtype == np.float32


def test_affine_scale_is_recovered_with_an_oracle_relative_depth():
    # Slanted plane 1.0–2.2 m: α = 1.2 m, β = 1.0 m (within s_max = 3.5, s_min = 1.49). From a = b = 0
    # (α = 1.75, β = 0.745) Adam at the paper's lr 5e-3 needs about 500 steps to settle within 1 %.
    aif = texture(96, 128)
    depth = slanted_plane(96, 128, 1.0, 2.2)
    frames = [BlurredFrame(_tensor(blur(aif, depth, 8.0)), LENS.at(8.0))]
    result = solve(
        _tensor(aif), frames, OraclePrior(depth), SolveOptions(fix_latent=True, iterations=600, init="paper")
    )
    assert result.alpha == pytest.approx(1.2, rel=0.01)
    assert result.beta == pytest.approx(1.0, rel=0.01)
    assert result.loss_history[-1] < 1e-3 * result.loss_history[0]


def test_a_and_b_start_from_the_cost_volume_and_settle_many_times_sooner():
    aif = texture(96, 128)
    depth = slanted_plane(96, 128, 1.0, 2.2)
    frames = [BlurredFrame(_tensor(blur(aif, depth, 8.0)), LENS.at(8.0))]

    def iterations_to_settle(init: str) -> int:
        scales = []
        options = SolveOptions(fix_latent=True, iterations=600, init=init)

        def progress(p) -> None:
            if p.stage == ITERATIONS_STAGE:
                scales.append((p.alpha, p.beta))

        solve(_tensor(aif), frames, OraclePrior(depth), options, progress=progress)
        off = [abs(a / 1.2 - 1) > 0.01 or abs(b / 1.0 - 1) > 0.01 for a, b in scales]
        return max((i + 1 for i, bad in enumerate(off) if bad), default=0)

    paper, dfd = iterations_to_settle("paper"), iterations_to_settle("dfd")
    assert paper > 300 and dfd < paper / 5, (paper, dfd)


def test_marigold_path_runs_decreases_the_loss_and_keeps_the_latent_on_its_sphere(tmp_path):
    embedding = build_tiny_marigold(tmp_path)
    components = load_marigold(tmp_path, empty_text_embedding=embedding)
    aif = texture(48, 64)
    depth = slanted_plane(48, 64, 1.2, 2.4)
    frames = [BlurredFrame(_tensor(blur(aif, depth, 8.0)), LENS.at(8.0))]
    prior = MarigoldLCMPrior(components, _tensor(aif), lr=1e-2)
    norms = []
    result = solve(
        _tensor(aif),
        frames,
        prior,
        SolveOptions(iterations=20),
        progress=lambda p: p.stage == ITERATIONS_STAGE and norms.append(float(prior.z_T.detach().norm())),
    )
    assert result.iterations_run == 20 and len(norms) == 20
    assert result.loss_history[-1] < result.loss_history[0]
    np.testing.assert_allclose(norms, math.sqrt(prior.z_T.numel()), rtol=1e-5)
    assert prior.z_T.shape == (1, 4, 24, 32)
    assert result.prior["prediction_type"] == "v_prediction" and result.prior["timestep"] == 999
    assert 0.0 < result.alpha < 3.5 and 0.0 < result.beta < 1.49


def test_marigold_prior_gradients_reach_only_the_latent(tmp_path):
    embedding = build_tiny_marigold(tmp_path)
    components = load_marigold(tmp_path, empty_text_embedding=embedding)
    prior = MarigoldLCMPrior(components, torch.rand(1, 3, 40, 56))
    depth = prior.relative_depth()
    assert depth.shape == (1, 1, 40, 56) and 0.0 <= float(depth.detach().min()) and float(depth.detach().max()) <= 1.0
    depth.mean().backward()
    assert prior.z_T.grad is not None and float(prior.z_T.grad.abs().sum()) > 0
    assert all(p.grad is None for p in components.unet.parameters())
    assert not prior.image_latent.requires_grad


def test_solver_is_deterministic_and_seeded(tmp_path):
    embedding = build_tiny_marigold(tmp_path)
    aif = texture(32, 48)
    frames = [BlurredFrame(_tensor(blur(aif, slanted_plane(32, 48, 1.2, 2.0), 8.0)), LENS.at(8.0))]

    def run(seed):
        components = load_marigold(tmp_path, empty_text_embedding=embedding)
        prior = MarigoldLCMPrior(components, _tensor(aif), seed=seed)
        return solve(_tensor(aif), frames, prior, SolveOptions(iterations=3, seed=seed))

    a, b, c = run(0), run(0), run(1)
    np.testing.assert_array_equal(a.depth_m, b.depth_m)
    assert a.loss_history == b.loss_history
    assert not np.array_equal(a.depth_m, c.depth_m)


def test_joint_loss_over_several_apertures_and_confidence():
    aif = texture(96, 128)
    depth = np.full((96, 128), 2.0, dtype=np.float32)
    scene = make_scene(aif, depth, f_numbers=(4.0, 8.0, 16.0))
    request = SolveRequest(SolveOptions(iterations=150), blurred="all", blurred_weights=(1.0, 1.0, 0.5))
    solved = solve_scene(scene, request)
    assert [f.f_number for f in solved.frames] == [4.0, 8.0, 16.0]
    inner = solved.result.depth_m[12:-12, 12:-12]  # the frame's edges lose light beyond it (zero flux)
    assert float(np.sqrt(np.mean((inner - 2.0) ** 2))) < 0.03
    assert float(np.median(inner)) == pytest.approx(2.0, rel=0.02)
    # The AIF (f/22) is itself blurred: the paper's pinhole model puts the plane ~5 % too near.
    pinhole = solve_scene(scene, SolveRequest(SolveOptions(aif_blur="ignore"), blurred="all")).result.depth_m
    assert abs(float(np.median(pinhole[12:-12, 12:-12])) - 2.0) > 2 * abs(float(np.median(inner)) - 2.0)
    assert solved.metrics is not None and solved.metrics.delta1 == 1.0
    conf = solved.result.confidence
    assert conf.shape == (96, 128) and 0.0 <= conf.min() and conf.max() <= 1.0
    # A flat patch has no defocus signal: its confidence must be below the textured rest.
    flat = aif.copy()
    flat[:, :48] = 0.3
    flat_scene = make_scene(flat, depth, f_numbers=(8.0,))
    flat_conf = solve_scene(flat_scene, SolveRequest(SolveOptions(iterations=30))).result.confidence
    assert flat_conf[20:76, 8:30].mean() < 0.5 * flat_conf[20:76, 70:120].mean()


def test_early_stop_on_a_plateau():
    aif = texture(48, 64)
    depth = np.full((48, 64), 1.8, dtype=np.float32)
    scene = make_scene(aif, depth)
    options = SolveOptions(iterations=400, early_stop_rel=1e-2, early_stop_patience=10, dfd_refine=True)
    solved = solve_scene(scene, SolveRequest(options))
    assert solved.result.stopped_early and solved.result.iterations_run < 400
    # The refinement returns its best iterate: never a higher loss than where it started.
    assert solved.result.final_loss <= solved.result.loss_history[0] * (1 + 1e-6)


def test_should_stop_ends_the_solve_in_the_cost_volume_or_at_an_iteration_and_nothing_is_written(tmp_path):
    from depth_server.solve_job import solve_scene_dir
    from tests.support.scenes import write_test_scene

    scene_dir = write_test_scene(tmp_path / "scene", texture(48, 64), np.full((48, 64), 1.8, np.float32))
    unpolished = {"dfd_polish_px": 1}  # the polish asks too (tests/solver/test_cost_volume.py)
    whole = solve_scene_dir(scene_dir, tmp_path / "whole", SolveRequest(SolveOptions(iterations=3, dfd_refine=True,
                                                                                     **unpolished)))  # fmt: skip
    assert not whole.result.stopped and (tmp_path / "whole" / "depth.npy").is_file()
    hypotheses = whole.result.prior["cost_volume"]["hypotheses"]
    options = SolveOptions(iterations=50, dfd_refine=True, early_stop_patience=10**6, **unpolished)
    # Asked before every hypothesis of the cost volume, once after the setup, then before each iteration.
    for stop_at, iterations_run in ((5, 0), (hypotheses + 4, 2)):
        asked: list[bool] = []

        def should_stop(stop_at: int = stop_at, asked: list[bool] = asked) -> bool:
            asked.append(True)
            return len(asked) >= stop_at

        out = tmp_path / f"out-{stop_at}"
        solved = solve_scene_dir(scene_dir, out, SolveRequest(options), should_stop=should_stop)
        assert solved.result.stopped and solved.result.iterations_run == iterations_run and solved.metrics is None
        assert len(asked) == stop_at and not out.exists()


def test_frame_selection():
    scene = make_scene(texture(16, 16), np.full((16, 16), 1.6, np.float32), f_numbers=(4.0, 11.0, 16.0))
    assert [f.f_number for f in SolveRequest().frames_of(scene.info)[0]] == [4.0, 11.0, 16.0]  # default: all
    assert [f.f_number for f in select_blurred(scene.info, [16, 4])] == [16.0, 4.0]
    with pytest.raises(ValueError, match="no blurred frame at f/8; it has f/4, f/11, f/16"):
        select_blurred(scene.info, [8])
    with pytest.raises(ValueError, match="blurred must be f-numbers or 'all', got \\(\\)"):
        SolveRequest(blurred=())


def test_bad_solver_inputs():
    aif = torch.rand(1, 3, 16, 16)
    frame = BlurredFrame(torch.rand(1, 3, 16, 16), LENS.at(8.0))
    with pytest.raises(ValueError, match=r"frames\[0\] has shape \(1, 3, 16, 12\)"):
        solve(aif, [BlurredFrame(torch.rand(1, 3, 16, 12), LENS.at(8.0))], SmoothDepthPrior(16, 16))
    with pytest.raises(ValueError, match="at least one blurred frame"):
        solve(aif, [], SmoothDepthPrior(16, 16))
    with pytest.raises(ValueError, match="s_min must be < s_max, got s_min=3.5 ≥ s_max=1.49"):
        SolveOptions(s_min=3.5, s_max=1.49)
    with pytest.raises(ValueError, match="s_min must be < s_max"):
        SolveOptions(s_min=2.0, s_max=2.0)
    with pytest.raises(ValueError, match="max_window must be an odd integer"):
        SolveOptions(max_window=64)
    with pytest.raises(ValueError, match="iterations must be an integer ≥ 1, got 0"):
        SolveOptions(iterations=0)
    with pytest.raises(ValueError, match="lr_latent must be a finite number > 0, got -1.0"):
        SolveOptions(lr_latent=-1.0)
    with pytest.raises(ValueError, match="holds nothing beyond the focus distance"):
        solve(aif, [frame], SmoothDepthPrior(16, 16), SolveOptions(dfd_far_m=0.5))
    with pytest.raises(ValueError, match="dfd_near_m must be < dfd_far_m"):
        SolveOptions(dfd_near_m=2.0, dfd_far_m=1.0)
    with pytest.raises(ValueError, match="aif_blur must be one of"):
        SolveOptions(aif_blur="maybe")
    with pytest.raises(ValueError, match="fix_latent leaves prior 'none' with nothing to optimise"):
        solve(aif, [frame], SmoothDepthPrior(16, 16), SolveOptions(fix_latent=True))
    with pytest.raises(ValueError, match="border_px=8 leaves no pixel"):
        solve(aif, [frame], SmoothDepthPrior(16, 16), SolveOptions(border_px=8))
    with pytest.raises(ValueError, match="share one focus distance"):
        other = BlurredFrame(frame.image, LENS.at(4.0).__class__(0.05, 1.0, 4.0, 32e-6))
        solve(aif, [frame, other], SmoothDepthPrior(16, 16))
    with pytest.raises(ValueError, match="prior must be one of"):
        SolveRequest(prior="midas")
    with pytest.raises(ValueError, match="psf must be one of"):
        SolveOptions(psf="box")


def test_near_side_prior_none():
    aif = texture(64, 64)
    depth = np.full((64, 64), 0.6, dtype=np.float32)
    frames = [BlurredFrame(_tensor(blur(aif, depth, 8.0)), LENS.at(8.0))]
    options = SolveOptions(side="near", dfd_near_m=0.4)
    result = solve(_tensor(aif), frames, SmoothDepthPrior(64, 64), options)
    assert result.prior["depth_range_m"] == [0.4, 0.8]
    assert float(np.abs(result.depth_m - 0.6).mean()) < 0.01


def test_a_diverging_solve_stops_with_a_clear_error():
    """The loop renders without re-checking its inputs every iteration; a depth that turns non-finite still
    ends the solve with a message, not with whatever the forward model would do with NaN."""

    class Diverging(SmoothDepthPrior):
        calls = 0

        def relative_depth(self):
            Diverging.calls += 1
            field = super().relative_depth()
            return field * float("nan") if Diverging.calls > 3 else field

    aif = torch.rand(1, 3, 32, 32)
    blurred = BlurredFrame(torch.rand(1, 3, 32, 32), LENS.at(8.0))
    options = SolveOptions(iterations=10, dfd_refine=True, early_stop_patience=10**6)
    with pytest.raises(InputError, match=r"the solve diverged at iteration \d+ \(depth_m holds non-finite values\)"):
        solve(aif, [blurred], Diverging(32, 32), options)
    with pytest.raises(InputError, match="frames\\[0\\] must be a floating-point image holding only finite values"):
        solve(aif, [BlurredFrame(torch.full((1, 3, 32, 32), float("inf")), LENS.at(8.0))], SmoothDepthPrior(32, 32))


@pytest.mark.parametrize("prior_kind", ["none", "oracle", "marigold"])
def test_each_iteration_reads_the_host_once(monkeypatch, tmp_path, prior_kind):
    """Every host read of a tensor (float(), .item(), .tolist(), bool(), .numpy()) made by the loop outside torch
    itself (Adam reads its step counter, which lives on the host) is counted: N more iterations make N more reads,
    and the losses, α and β read that way are those of each iteration."""
    aif = texture(48, 64)
    depth = slanted_plane(48, 64, 1.2, 2.0)
    frames = [BlurredFrame(_tensor(blur(aif, depth, f)), LENS.at(f)) for f in (8.0, 5.6)]
    components = None
    if prior_kind == "marigold":
        components = load_marigold(tmp_path, empty_text_embedding=build_tiny_marigold(tmp_path))
    reads = {"n": 0}
    for name in ("__float__", "__bool__", "__int__", "__index__", "item", "tolist", "numpy"):
        real = getattr(torch.Tensor, name)

        def counted(self, *args, _real=real, **kwargs):
            reads["n"] += not sys._getframe(1).f_code.co_filename.startswith(TORCH_DIR)
            return _real(self, *args, **kwargs)

        monkeypatch.setattr(torch.Tensor, name, counted)

    def run(iterations: int):
        if prior_kind == "none":
            prior = SmoothDepthPrior(48, 64)
            options = SolveOptions(iterations=iterations, dfd_refine=True, early_stop_patience=10**6)
        elif prior_kind == "oracle":
            prior, options = OraclePrior(depth), SolveOptions(fix_latent=True, iterations=iterations, init="paper")
        else:
            prior, options = MarigoldLCMPrior(components, _tensor(aif)), SolveOptions(iterations=iterations)
        reported = []
        reads["n"] = 0
        result = solve(_tensor(aif), frames, prior, options, progress=reported.append)
        seen = [p for p in reported if p.stage == ITERATIONS_STAGE]
        volume = [p for p in reported if p.stage == COST_VOLUME_STAGE]
        if prior_kind != "oracle":  # the others start from the cost volume, which reports each hypothesis
            n = result.prior["cost_volume"]["hypotheses"]
            assert [(p.iteration, p.iterations, p.loss) for p in volume] == [(k, n, None) for k in range(1, n + 1)]
        assert reported == volume + seen  # the cost volume's, then the iterations'
        assert result.iterations_run == iterations and [p.iteration for p in seen] == list(range(1, iterations + 1))
        assert {p.iterations for p in seen} == {iterations}
        assert [p.loss for p in seen] == result.loss_history
        if prior_kind != "none":
            assert [p.alpha for p in seen] == result.alpha_history and seen[-1].alpha == result.alpha
        return reads["n"]

    run(1)  # fills the process's caches first (a kink table is built from host reads once, whichever solve asks)
    assert run(10) - run(5) == 5


def test_priors_on_shared_components_keep_their_own_scheduler(tmp_path):
    """A worker's jobs share the loaded components: a prior's denoising step must not change another's."""
    components = load_marigold(tmp_path, empty_text_embedding=build_tiny_marigold(tmp_path))
    shared_config = dict(components.scheduler.config)
    first = MarigoldLCMPrior(components, torch.rand(1, 3, 40, 56), seed=1)
    alone = first.relative_depth().detach()
    second = MarigoldLCMPrior(components, torch.rand(1, 3, 32, 48), seed=2)
    for _ in range(3):
        second.relative_depth()
        torch.testing.assert_close(first.relative_depth().detach(), alone, rtol=0, atol=0)
    assert first.scheduler is not second.scheduler is not components.scheduler
    assert components.scheduler.num_inference_steps is None and dict(components.scheduler.config) == shared_config


@pytest.mark.parametrize("aif_blur", ["pinhole", "model"])
def test_the_solve_step_compiles_to_one_graph_with_the_eager_gradients(aif_blur):
    """``torch.compile`` traces an iteration's differentiable part — the affine map, every frame's residual (the
    cross-convolution one when the AIF's blur is modelled), the loss — as one graph (fullgraph: no break, no host
    read) whose loss and (a, b) gradients are the eager ones. aot_eager runs AOT autograd's traced backward without
    generating code (the GPU bench compiles for real)."""
    import warnings

    from depth_server.solver.depth_maps import AffineDepth
    from depth_server.solver.forward_model import ForwardModel, border_mask

    aif = texture(32, 48)
    depth = slanted_plane(32, 48, 1.2, 2.0)
    frames = [BlurredFrame(_tensor(blur(aif, depth, 8.0)), LENS.at(8.0), weight=0.5)]
    mask = border_mask((32, 48), 3, torch.device("cpu"))
    model = ForwardModel(_tensor(aif), frames, mask, SolveOptions(), LENS.at(22.0) if aif_blur == "model" else None)
    mapping = AffineDepth(1.49, 3.5, 5e-3, torch.device("cpu"))
    relative = OraclePrior(depth).relative
    max_cocs, _ = model.windows(mapping(relative))

    def step(relative: torch.Tensor) -> torch.Tensor:
        return model.loss(model.residuals(mapping(relative), max_cocs))

    torch._dynamo.reset()
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*lru_cache.*")  # the offsets' cache, traced through
        compiled = torch.compile(step, backend="aot_eager", fullgraph=True)
        got = compiled(relative)
    got_grads = torch.autograd.grad(got, [mapping.a, mapping.b])
    want = step(relative)
    want_grads = torch.autograd.grad(want, [mapping.a, mapping.b])
    torch.testing.assert_close(got, want, rtol=1e-6, atol=0)
    for g, w in zip(got_grads, want_grads, strict=True):
        torch.testing.assert_close(g, w, rtol=1e-5, atol=1e-9)
    torch._dynamo.reset()


def test_the_cross_convolution_data_term_vanishes_at_the_true_depth_and_has_float64_gradients():
    """With the AIF's own blur modelled, the data term of a plane rendered by the simulator (AIF at f/22 and f/8,
    both defocused) is zero at its depth inside the border, larger away from it; its gradient in depth passes a
    float64 gradcheck, and so does the kernel energy that normalises it."""
    from depth_server.optics.cross_residual import kernel_energy
    from depth_server.solver.forward_model import ForwardModel, border_mask

    aif_lens, lens = LENS.at(22.0), LENS.at(8.0)
    sharp = texture(40, 48).astype(np.float64)
    plane = np.full((40, 48), 2.1)
    image = lambda n: _tensor(blur(sharp, plane, n).astype(np.float64))  # noqa: E731
    frames = [BlurredFrame(image(8.0), lens)]
    mask = border_mask((40, 48), 10, torch.device("cpu"))
    model = ForwardModel(image(22.0), frames, mask, SolveOptions(), aif_lens)
    losses = {d: float(model.evaluate(torch.full((1, 1, 40, 48), d, dtype=torch.float64))[1]) for d in (1.9, 2.1, 2.3)}
    scale = float((frames[0].image ** 2).mean())
    assert losses[2.1] < 1e-12 * scale < losses[1.9] and losses[2.1] < losses[2.3]

    depth = (2.1 + 0.2 * torch.rand(1, 1, 12, 14, dtype=torch.float64)).requires_grad_()
    small = ForwardModel(image(22.0)[..., :12, :14], [BlurredFrame(image(8.0)[..., :12, :14], lens)],
                         torch.ones(1, 1, 12, 14, dtype=torch.float64), SolveOptions(), aif_lens)  # fmt: skip
    max_cocs, _ = small.windows(depth.detach())
    assert torch.autograd.gradcheck(lambda d: small.residuals(d, max_cocs)[0], (depth,), atol=1e-6)
    coc = (0.3 + 7 * torch.rand(20, dtype=torch.float64)).requires_grad_()
    assert torch.autograd.gradcheck(lambda c: kernel_energy("disc", c, 8.0), (coc,))


def test_confidence_is_zero_where_blur_cannot_tell_depth():
    """The widest frame's CoC below a pixel (a delta PSF) or within a hair of its value at infinity: no depth cue,
    whatever the cost curve says; from half a pixel beyond either, full."""
    from depth_server.solver.confidence import identifiable

    lens = LENS.at(8.0)  # 32 µm: CoC 13 px at infinity
    frames = [BlurredFrame(torch.zeros(1, 3, 1, 5), lens), BlurredFrame(torch.zeros(1, 3, 1, 5), LENS.at(11.0))]
    k, focus = lens.coc_scale_px, lens.focus_distance_m
    coc = torch.tensor([0.5, 1.0, 1.25, 3.0, k - 0.1], dtype=torch.float64)
    depth = focus / (1.0 - coc / k)  # far side
    got = identifiable(depth.reshape(1, 1, 1, 5), frames)[0, 0, 0]
    torch.testing.assert_close(got, torch.tensor([0.0, 0.0, 0.5, 1.0, 0.2], dtype=torch.float64))


def test_a_clamped_psf_and_a_coarser_cost_volume_are_said_once_in_words():
    import warnings

    aif = texture(40, 40)
    depth = np.full((40, 40), 0.5, dtype=np.float32)
    frames = [BlurredFrame(_tensor(blur(aif, depth, 2.0)), LENS.at(2.0))]
    options = SolveOptions(side="near", dfd_near_m=0.1, max_window=9, border_px=4)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no Python warning with a source line reaches the user
        result = solve(_tensor(aif), frames, SmoothDepthPrior(40, 40), options)
    stepped, clamped = result.notes
    assert stepped.startswith("the cost volume stepped ") and "instead of 0.25 px" in stepped, stepped
    assert result.prior["cost_volume"]["step_px"] > 0.25 and result.prior["cost_volume"]["hypotheses"] <= 256
    assert "max_window 9 holds 9 px: the PSF was clamped there" in clamped, clamped
    wide = solve(_tensor(aif), frames, SmoothDepthPrior(40, 40), SolveOptions(side="near", dfd_near_m=0.4))
    assert wide.notes == []
