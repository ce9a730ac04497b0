"""Inference-time optimisation of metric depth through the defocus forward model (the paper's Eq. 7).

    min over a, b, z_T of  Σ_k w_k ‖x_b,k − g(x, d_m, f, F, N_k)‖²   s.t. ‖z_T‖ = √M
    d_m = s_max·σ(a)·d + s_min·σ(b),   d = prior(z_T) ∈ [0, 1]

Read top to bottom: parameters, optimiser, loss, projection, as in the paper. The weight-free prior
(``none``) starts from the defocus cost volume's depth (:mod:`depth_server.solver.cost_volume`) and refines it
through the exact scatter model; its best iterate is returned and it stops on a loss plateau by default.
With ``aif_blur="model"`` the AIF is itself defocused (its CoC is N_b/N_aif of each blurred frame's), and
the data term is the cross-convolution residual of :class:`ForwardModel`, exact for either frame's blur.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
import torch

from defocus_common.errors import InputError
from defocus_common.lens import ThinLens
from defocus_common.solve_options import COST_VOLUME_STAGE, Progress, SolveOptions, planned_iterations
from depth_server.optics.diffraction import Diffraction
from depth_server.optics.psf import get_psf
from depth_server.prior.base import DepthPrior
from depth_server.solver.confidence import confidence_map, identifiable
from depth_server.solver.defocus_depth import estimate_depth
from depth_server.solver.depth_maps import AffineDepth, MetricDepth, fit_affine
from depth_server.solver.filters import quantile
from depth_server.solver.focus_step import fit_focus_step, lone_side_map, step_note, stepped_lens
from depth_server.solver.forward_model import ForwardModel, auto_border, border_mask
from depth_server.solver.frames import BlurredFrame, DefocusInputs, Stopped
from depth_server.solver.hypotheses import resolved_side
from depth_server.solver.straddle import straddle_warning


@dataclass
class SolveResult:
    """depth_m and confidence are [H, W] float32 at the AIF resolution."""

    depth_m: np.ndarray
    confidence: np.ndarray
    alpha: float | None
    beta: float | None
    loss_history: list[float]
    final_loss: float
    iterations_run: int
    stopped_early: bool
    timings: dict[str, float]
    """Seconds per stage: ``cost_volume_s`` (where one ran), ``setup_s`` (the prior and the forward model),
    ``iterations_s`` and ``per_iteration_s`` (where iterations ran), ``total_s``; the scene's solve adds
    ``classic_dfd_s`` (its baseline) and the result folder ``writing_s``."""
    prior: dict[str, Any]
    options: dict[str, Any] = field(default_factory=dict)
    alpha_history: list[float] = field(default_factory=list)
    """α and β after each iteration (empty for priors without the affine scale)."""
    beta_history: list[float] = field(default_factory=list)
    initial_depth_m: np.ndarray | None = None
    """The cost volume's depth alone (unconfident pixels filled) [H, W]: the weight-free path's start, and
    what Marigold's α, β are fitted to with ``init="dfd"``; None when no cost volume ran."""
    stopped: bool = False
    """``should_stop`` asked the solve to stop: no answer (the depth is empty; the iterations run and their losses
    are kept)."""
    notes: list[str] = field(default_factory=list)
    """What a person should know about how the depth was reached, each once, in words (a PSF clamped to the
    render window, a cost volume stepped coarser than asked)."""
    side: np.ndarray | None = None
    """[H, W] uint8 where a focus-stepped frame told the sides of the focus distance apart (``side`` auto): each
    pixel's side (:data:`~.focus_step.SIDE_NEAR`, ``SIDE_FAR``, ``SIDE_UNDECIDED``), from the volume over both sides
    or, where the fit found the whole scene on one side (:func:`~.focus_step.lone_side`), that side; else None."""
    warnings: list[str] = field(default_factory=list)
    """What the solve's own evidence says may be wrong with the capture (a scene that straddles the focus
    distance without a focus-stepped frame, :mod:`.straddle`)."""


DFD_EARLY_STOP_REL = 1e-3  # prior none stops on this plateau unless the options give another


def stopped_result(
    aif: torch.Tensor, options: SolveOptions, seconds: float, stage: str = "cost_volume_s"
) -> SolveResult:
    """What a solve stopped before it had a depth returns: ``stopped`` set, nothing to write; ``seconds`` spent, in
    ``stage`` (a timing's name)."""
    empty = np.zeros(aif.shape[-2:], np.float32)
    return SolveResult(
        depth_m=empty,
        confidence=empty,
        alpha=None,
        beta=None,
        loss_history=[],
        final_loss=math.nan,
        iterations_run=0,
        stopped_early=False,
        timings={stage: seconds, "total_s": seconds},
        prior={},
        options=asdict(options),
        stopped=True,
    )


def _check_inputs(
    aif: torch.Tensor, frames: Sequence[BlurredFrame], options: SolveOptions, aif_lens: ThinLens | None
) -> ThinLens | None:
    """Refuse what the solve cannot use, naming it; return the AIF lens whose blur is modelled (None: a pinhole
    AIF). Checked once here, not in every render of the loop: the depth the loop renders is bounded by
    construction."""
    if aif.dim() != 4 or aif.shape[0] != 1:
        raise InputError(f"aif must have shape [1, C, H, W], got {tuple(aif.shape)}")
    if not frames:
        raise InputError("frames must hold at least one blurred frame")
    for k, frame in enumerate(frames):
        if frame.image.shape != aif.shape:
            raise InputError(
                f"frames[{k}] has shape {tuple(frame.image.shape)}, the aif {tuple(aif.shape)}: they must match"
            )
        if not (frame.weight > 0 and math.isfinite(frame.weight)):
            raise InputError(f"frames[{k}].weight must be finite and > 0, got {frame.weight}")
    for name, image in (("aif", aif), *((f"frames[{k}]", f.image) for k, f in enumerate(frames))):
        if not image.dtype.is_floating_point or not bool(torch.isfinite(image).all()):
            raise InputError(f"{name} must be a floating-point image holding only finite values")
    bracket = [frame for frame in frames if frame.focus_step is None]
    if not bracket:
        raise InputError("frames must hold at least one frame of the bracket besides a focus-stepped one")
    if len(bracket) < len(frames) - 1:
        raise InputError(f"frames may hold one focus-stepped frame, got {len(frames) - len(bracket)}")
    if frames[0].focus_step is not None:
        raise InputError("frames[0] must be a frame of the bracket (the focus-stepped frame comes after them)")
    focus = bracket[0].lens.focus_distance_m
    if any(frame.lens.focus_distance_m != focus for frame in bracket):
        raise InputError("all blurred frames of the bracket must share one focus distance")
    modelled_aif = aif_lens if options.aif_blur == "model" else None
    if modelled_aif is not None and any(f.lens.f_number >= modelled_aif.f_number for f in frames):
        raise InputError("every blurred frame needs a lower f-number than the AIF's (or aif_blur='ignore')")
    return modelled_aif


class _Iterates:
    """The loop's record on the host: each iteration's loss and (α, β), the best iterate (kept on the weight-free
    path), the plateau. Each iteration reads the host once: the windows its renders need, with the previous
    iteration's values riding along (:meth:`carried`, then :meth:`take`), so the device never waits for the host
    in between; a plateau therefore stops before the next step, as if it were seen at once."""

    def __init__(
        self,
        options: SolveOptions,
        weight_free: bool,
        iterations: int,
        progress: Callable[[Progress], None] | None,
        start: float,
    ) -> None:
        self.options, self.iterations, self.progress, self.start = options, iterations, progress, start
        self.keep_best = weight_free  # the weight-free path returns its best iterate
        self.early_stop_rel = options.early_stop_rel
        if self.keep_best and self.early_stop_rel is None:
            self.early_stop_rel = DFD_EARLY_STOP_REL
        self.history: list[float] = []
        self.alphas: list[float] = []
        self.betas: list[float] = []
        self.best: tuple[float, torch.Tensor] | None = None
        self.pending: tuple[int, torch.Tensor, torch.Tensor] | None = None  # (iteration, [loss, α, β], depth)

    def defer(self, iteration: int, values: torch.Tensor, depth_m: torch.Tensor) -> None:
        """An iteration done: its [loss, α, β] stay on the device until the next read."""
        self.pending = (iteration, values, depth_m.detach())

    def carried(self) -> torch.Tensor | None:
        """The values waiting to ride along with the next host read."""
        return None if self.pending is None else self.pending[1]

    def take(self, values: list[float]) -> bool:
        """The waiting iteration's values as read on the host; True when the loss has reached its plateau."""
        if self.pending is None:
            return False
        iteration, _, depth_m = self.pending
        self.pending = None
        return self._record(iteration, values, depth_m)

    def flush(self) -> bool | None:
        """The loop ended: read the last iteration's values (None when nothing waits); True at a plateau."""
        if self.pending is None:
            return None
        return self._record(self.pending[0], self.pending[1].tolist(), self.pending[2])

    def _record(self, iteration: int, values: list[float], depth_m: torch.Tensor) -> bool:
        loss, alpha, beta = values[0], *(values[1:] or (None, None))
        if not math.isfinite(loss):
            raise InputError(
                f"the solve diverged at iteration {iteration} (the loss became {loss}); lower lr_latent or lr_scale"
            )
        self.history.append(loss)
        if self.keep_best and (self.best is None or loss < self.best[0]):
            self.best = (loss, depth_m)
        if alpha is not None:
            self.alphas.append(alpha)
            self.betas.append(beta)
        if self.progress is not None:
            self.progress(Progress(iteration, self.iterations, loss, alpha, beta, time.perf_counter() - self.start))
        patience = self.options.early_stop_patience
        if self.early_stop_rel is not None and len(self.history) > patience:
            past = self.history[-patience - 1]
            return past - self.history[-1] < self.early_stop_rel * abs(past)
        return False


def solve(
    aif: torch.Tensor,
    frames: Sequence[BlurredFrame],
    prior: DepthPrior,
    options: SolveOptions = SolveOptions(),
    progress: Callable[[Progress], None] | None = None,
    aif_lens: ThinLens | None = None,
    should_stop: Callable[[], bool] | None = None,
    diffraction: Diffraction | None = None,
) -> SolveResult:
    """Optimise the prior and the depth map so the forward model reproduces every blurred frame.

    Args:
        aif: [1, C, H, W] linear all-in-focus image.
        frames: the blurred observations, same shape as ``aif``, with their lenses (one focus distance).
        prior: the depth prior, built for this image (see :mod:`depth_server.prior`).
        options: solver settings.
        progress: called after every hypothesis of the cost volume and every iteration (:class:`Progress`).
        aif_lens: the AIF frame's lens (its f-number); with ``options.aif_blur == "model"`` its own defocus
            is modelled. None treats the AIF as a pinhole image.
        should_stop: asked before every hypothesis of the cost volume, once the setup is done and before every
            iteration; True ends the solve there with ``SolveResult.stopped`` set (a cancelled job, a server
            shutting down).
        diffraction: the apertures' diffraction, part of every frame's PSF in every stage (None: frames without
            it); :mod:`depth_server.optics.diffraction`.
    """
    start = time.perf_counter()
    # 1. Check the inputs: aif and frames [1, C, H, W], finite, one focus distance.
    modelled_aif = _check_inputs(aif, frames, options, aif_lens)
    device = aif.device
    diffraction = None if diffraction is None else diffraction.for_channels(aif.shape[1])

    # 2. Initialise: the cost volume's depth [1, 1, H, W] (the weight-free start, or init "dfd"), the prior's
    #    parameters (z_T [1, 4, h, w], or the correction grid over the cost volume's start) and the depth mapping
    #    (a, b for an affine prior), the optimiser, the forward model.
    estimate, cost_volume_s, step, volume_options, left_out = None, 0.0, None, options, []
    if any(f.focus_step is not None for f in frames) and options.side != "auto":
        # a focus-stepped frame tells the sides apart; given the side, the bracket alone gives the better depth
        frames = [f for f in frames if f.focus_step is None]
        left_out = [f"the focus-stepped frame was left out: --side {options.side} gives the side, and the depth "
                    "comes from the bracket alone"]  # fmt: skip
    if any(f.focus_step is not None for f in frames):  # its focus distance, from the images
        inputs = DefocusInputs(aif, tuple(frames), modelled_aif, "both", options.dfd_near_m, options.dfd_far_m,
                               options.psf, diffraction)  # fmt: skip
        step = fit_focus_step(inputs)
        frames = [replace(f, lens=stepped_lens(f.lens, inputs.focus_distance_m, step.diopters)) if f.focus_step
                  else f for f in frames]  # fmt: skip
        near_m, far_m = step.depth_range_m  # both sides: no wider than the fit found (the user's bounds within)
        volume_options = replace(options, dfd_near_m=near_m, dfd_far_m=far_m)
        if step.lone_side is not None:  # the frame told the side; the bracket, the depth
            frames = [f for f in frames if f.focus_step is None]
            volume_options = replace(volume_options, side=step.lone_side)
    weight_free = not prior.affine
    if weight_free or options.init == "dfd":

        def hypothesis_done(done: int, total: int) -> None:
            if progress is not None:
                progress(Progress(done, total, None, None, None, time.perf_counter() - start, COST_VOLUME_STAGE))

        try:
            estimate = estimate_depth(aif, frames, volume_options, modelled_aif, should_stop, hypothesis_done,
                                      diffraction)  # fmt: skip
        except Stopped:
            return stopped_result(aif, options, time.perf_counter() - start)
        cost_volume_s = time.perf_counter() - start
    if prior.affine:
        mapping: AffineDepth | MetricDepth = AffineDepth(options.s_min, options.s_max, options.lr_scale, device)
        if estimate is not None:
            with torch.no_grad():
                fit_affine(mapping, prior.relative_depth(), estimate.depth_m, estimate.volume.confidence)
    else:
        lo, hi = estimate.bounds_m
        prior.initialise(1.0 / estimate.depth_m, (1.0 / hi, 1.0 / lo))
        mapping = MetricDepth(lo, hi)
    groups = prior.param_groups(options.fix_latent) + mapping.param_groups()
    if not groups:
        raise InputError(f"fix_latent leaves prior {prior.name!r} with nothing to optimise")
    fixed_relative = None
    if options.fix_latent:
        with torch.no_grad():
            fixed_relative = prior.relative_depth()

    shape = (aif.shape[-2], aif.shape[-1])
    psf = get_psf(options.psf)  # resolved once: every render and kernel below takes this one
    border = auto_border(mapping, frames, psf, options, shape) if options.border_px is None else options.border_px
    scored = None if estimate is None else estimate.inputs.scored_images  # the same frames, as the volume scored them
    model = ForwardModel(aif, frames, border_mask(shape, border, device), options, modelled_aif, psf, diffraction,
                         scored)  # fmt: skip

    setup_s = time.perf_counter() - start - cost_volume_s
    iterations = planned_iterations(options, weight_free)
    record = _Iterates(options, weight_free, iterations, progress, start)
    # built only where it will step: torch's optimisers import torch._dynamo on first use (a second or more)
    optimiser = torch.optim.Adam(groups) if iterations else None

    # 3. Iterate: render → loss → backward → step → project. Decisions on a loss (progress, the plateau,
    #    divergence) come one iteration late: _Iterates reads it with the next iteration's windows.
    loop_start = time.perf_counter()
    stopped = should_stop is not None and should_stop()
    stopped_early = False
    for iteration in range(0 if stopped else iterations):
        if should_stop is not None and should_stop():
            stopped = True
            break
        optimiser.zero_grad(set_to_none=True)
        relative = fixed_relative if fixed_relative is not None else prior.relative_depth()
        depth = mapping(relative)  # [1, 1, H, W] metres
        max_cocs, carried = model.windows(depth, record.carried())
        if record.take(carried):
            stopped_early = True
            break
        try:  # the defocus data term, plus the prior's own regulariser (zero for Marigold)
            loss = model.loss(model.residuals(depth, max_cocs)) + prior.regulariser()
        except InputError as error:  # the one check left in the loop: a depth gone non-finite
            raise InputError(
                f"the solve diverged at iteration {iteration + 1} ({error}); lower lr_latent or lr_scale"
            ) from None
        loss.backward()
        optimiser.step()
        prior.project()  # ‖z_T‖ = √M for Marigold; nothing for the others
        record.defer(iteration + 1, torch.cat([loss.detach().reshape(1), mapping.scalars().to(device)]), depth)
    last = record.flush()
    if stopped:  # a stopped solve writes nothing: no final evaluation (at 2808×1872 it would take seconds)
        return replace(stopped_result(aif, options, time.perf_counter() - start), iterations_run=len(record.history),
                       loss_history=record.history)  # fmt: skip
    stopped_early = stopped_early if last is None else last
    solve_s = time.perf_counter() - loop_start
    history, alphas, betas, best = record.history, record.alphas, record.betas, record.best

    # 4. Finish: the last iterate (the best one on the weight-free path), its confidence [1, 1, H, W], the record.
    with torch.no_grad():
        relative = fixed_relative if fixed_relative is not None else prior.relative_depth()
        depth = mapping(relative)
        residuals, data = model.evaluate(depth)
        final_loss = float(data + prior.regulariser())
        if best is not None and best[0] < final_loss:
            depth = best[1]
            residuals, _ = model.evaluate(depth)
            final_loss = float(best[0])  # its own loss: the prior's regulariser has moved on with its parameters since
        confidence = confidence_map(depth, frames, residuals, options)
        if estimate is not None:  # the cost curve's own confidence: low where the scene is textureless
            cues = estimate.volume.confidence
            curve = cues / quantile(cues.float(), 0.95).clamp_min(1e-12)
            confidence = torch.sqrt(confidence * curve.clamp(0.0, 1.0))
        confidence = confidence * identifiable(depth, [f for f in frames if f.focus_step is None])
        sides = None if estimate is None else estimate.side
        if step is not None and step.lone_side is not None:  # the volume covered that side alone
            sides = lone_side_map(depth, step.lone_side, max((f.lens for f in frames), key=lambda x: x.coc_scale_px))
        straddles = None if estimate is None or step is not None else straddle_warning(
            depth, aif, frames, resolved_side(options.side, False))  # fmt: skip
    alpha, beta = mapping.alpha_beta()
    return SolveResult(
        depth_m=depth[0, 0].float().cpu().numpy(),
        confidence=confidence[0, 0].float().cpu().numpy(),
        alpha=alpha,
        beta=beta,
        loss_history=history,
        alpha_history=alphas,
        beta_history=betas,
        final_loss=final_loss,
        iterations_run=len(history),
        stopped_early=stopped_early,
        timings={
            **({"cost_volume_s": cost_volume_s} if estimate is not None else {}),
            "setup_s": setup_s,
            **({"iterations_s": solve_s, "per_iteration_s": solve_s / len(history)} if history else {}),
            "total_s": time.perf_counter() - start,
        },
        prior=dict(
            prior.describe(),
            border_px=border,
            depth_range_m=list(mapping.depth_range()),
            aif_blur=options.aif_blur if aif_lens is not None else "ignore (no AIF lens given)",
            **({} if estimate is None else {"cost_volume": estimate.volume.describe()}),
            **({} if step is None else {"focus_step": step.describe()}),
        ),
        side=None if sides is None else sides[0, 0].cpu().numpy(),
        initial_depth_m=None if estimate is None else estimate.depth_m[0, 0].float().cpu().numpy(),
        options=asdict(options),
        notes=[
            *(estimate.volume.notes if estimate is not None else ()),
            *model.clamp_note(),
            *([] if step is None else [step_note(step, sides)]),
            *left_out,
        ],
        warnings=[] if straddles is None else [straddles],
    )
