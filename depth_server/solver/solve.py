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
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from defocus_common.errors import InputError
from defocus_common.lens import ThinLens
from defocus_common.solve_options import COST_VOLUME_STAGE, ITERATIONS_STAGE, SolveOptions, planned_iterations
from depth_server.optics import coc_diameter_px, largest_coc_px, plan_window, render_trusted
from depth_server.optics.coc import coc_ddepth_px_per_m
from depth_server.optics.cross_residual import kernel_energy
from depth_server.optics.psf import RadialPSF, get_psf
from depth_server.prior.base import DepthPrior
from depth_server.solver.cost_volume import (
    FAR_LIMIT_M,
    CostVolumeResult,
    Stopped,
    box_filter,
    cost_volume,
    cost_volume_depth,
    polish_inverse_depth,
)


@dataclass(frozen=True)
class BlurredFrame:
    """One defocused observation: image [1, C, H, W] (energy-normalised to the AIF), its lens, its loss weight."""

    image: torch.Tensor
    lens: ThinLens
    weight: float = 1.0
    name: str = ""


@dataclass(frozen=True)
class Progress:
    """One step of a solve's stage: ``stage`` is :data:`COST_VOLUME_STAGE` (``iteration`` counts the
    inverse-depth hypotheses done of ``iterations``; no loss yet) or :data:`ITERATIONS_STAGE` (the optimiser's
    iterations: refinement, or Marigold's). ``elapsed_s`` counts from the solve's start."""

    iteration: int
    iterations: int
    loss: float | None
    alpha: float | None
    beta: float | None
    elapsed_s: float
    stage: str = ITERATIONS_STAGE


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
    """``should_stop`` asked the solve to stop: the result is the state it stopped in, not an answer."""
    notes: list[str] = field(default_factory=list)
    """What a person should know about how the depth was reached, each once, in words (a PSF clamped to the
    render window, a cost volume stepped coarser than asked)."""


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


def _border_mask(shape: tuple[int, int], border: int, device: torch.device) -> torch.Tensor:
    h, w = shape
    if 2 * border >= min(h, w):
        raise InputError(f"border_px={border} leaves no pixel of a {h}×{w} frame for the loss; lower it")
    mask = torch.zeros((1, 1, h, w), device=device)
    mask[..., border : h - border, border : w - border] = 1.0
    return mask


def _auto_border(
    mapping: AffineDepth | MetricDepth,
    frames: Sequence[BlurredFrame],
    psf: RadialPSF,
    options: SolveOptions,
    shape: tuple[int, int],
) -> int:
    lo, hi = mapping.depth_range()
    worst = 0
    for frame in frames:
        ends = torch.tensor([max(lo, 1e-6), hi], dtype=torch.float64)
        worst = max(worst, plan_window(float(coc_diameter_px(ends, frame.lens).max()), psf, options.max_window).half_px)
    return min(worst, min(shape) // 8)


def confidence_map(
    depth_m: torch.Tensor,
    frames: Sequence[BlurredFrame],
    residuals: Sequence[torch.Tensor],
    options: SolveOptions,
    window: int = 9,
) -> torch.Tensor:
    """Per-pixel confidence in [0, 1] from the local defocus residual and the depth sensitivity of the CoC.

    A depth error δ changes the blur by about ½·|∇x_b|·|∂c/∂d|·δ (intensity), so with R the local mean squared
    residual and E the local mean of (½·|∇x_b|·|∂c/∂d|)², σ_d = sqrt(R / E) is a depth uncertainty in metres;
    confidence = 1 / (1 + σ_d / confidence_ref_m). Low where the scene is textureless (E → 0), where the model
    does not fit (occlusions, motion) and where the CoC barely changes with depth. ``residuals`` are the forward
    model's (:class:`ForwardModel`) at ``depth_m``; the gradient is the observed blurred frame's.
    """
    if len(residuals) != len(frames):
        raise InputError(f"confidence_map needs one residual per frame, got {len(frames)} and {len(residuals)}")
    for k, (frame, r) in enumerate(zip(frames, residuals, strict=True)):
        if r.shape[-2:] != depth_m.shape[-2:] or frame.image.shape[-2:] != depth_m.shape[-2:]:
            raise InputError(f"confidence_map: frames[{k}] and its residual must be {tuple(depth_m.shape[-2:])} like "
                             f"depth_m, got {tuple(frame.image.shape[-2:])} and {tuple(r.shape[-2:])}")  # fmt: skip
    residual = torch.zeros_like(depth_m)
    signal = torch.zeros_like(depth_m)
    for frame, r in zip(frames, residuals, strict=True):
        residual += frame.weight * (r**2).mean(dim=1, keepdim=True)
        image = frame.image
        gy = F.pad(image[..., 1:, :] - image[..., :-1, :], (0, 0, 0, 1))
        gx = F.pad(image[..., :, 1:] - image[..., :, :-1], (0, 1, 0, 0))
        gradient2 = (gx**2 + gy**2).mean(dim=1, keepdim=True)
        sensitivity = coc_ddepth_px_per_m(depth_m, frame.lens).abs()
        signal += frame.weight * 0.25 * gradient2 * sensitivity**2
    sigma_m = torch.sqrt(box_filter(residual, window) / (box_filter(signal, window) + 1e-20))
    return 1.0 / (1.0 + sigma_m / options.confidence_ref_m)


IDENTIFIABLE_PX = 0.5


def identifiable(depth_m: torch.Tensor, frames: Sequence[BlurredFrame]) -> torch.Tensor:
    """[1, 1, H, W] in [0, 1]: whether blur can tell depth here at all. The disc PSF is a delta below a CoC of one
    pixel, and beyond the focus distance the CoC tends to its value at infinity: with c the widest frame's CoC at
    each depth, 0 where c ≤ 1 px or c has reached that limit, 1 from IDENTIFIABLE_PX away from either, linear in
    between."""
    widest = max((f.lens for f in frames), key=lambda lens: lens.coc_scale_px)
    coc = coc_diameter_px(depth_m, widest)
    rising = ((coc - 1.0) / IDENTIFIABLE_PX).clamp(0.0, 1.0)
    changing = torch.where(
        depth_m > widest.focus_distance_m, ((widest.coc_scale_px - coc) / IDENTIFIABLE_PX).clamp(0.0, 1.0), 1.0
    )
    return rising * changing


DFD_EARLY_STOP_REL = 1e-3  # prior none stops on this plateau unless the options give another


@dataclass(frozen=True)
class DefocusEstimate:
    """The weight-free depth before any refinement: ``volume`` the cost volume's per-pixel result, ``depth_m`` its
    depth (unconfident pixels filled, median filtered; [1, 1, H, W] in metres) within ``bounds_m`` (far capped at
    FAR_LIMIT_M)."""

    volume: CostVolumeResult
    depth_m: torch.Tensor
    bounds_m: tuple[float, float]


def estimate_depth(
    aif: torch.Tensor,
    frames: Sequence[BlurredFrame],
    options: SolveOptions,
    aif_lens: ThinLens | None,
    should_stop: Callable[[], bool] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> DefocusEstimate:
    """The cost volume over the frames and its depth; :class:`Stopped` when ``should_stop`` says so;
    ``progress(done, hypotheses)`` after each hypothesis."""
    inputs = {  # what the volume and the polish read: the same frames, lenses and depth range
        "aif": aif, "images": [f.image for f in frames], "lenses": [f.lens for f in frames],
        "weights": [f.weight for f in frames], "aif_lens": aif_lens, "side": options.side,
        "near_m": options.dfd_near_m, "far_m": options.dfd_far_m, "psf": options.psf,
    }  # fmt: skip
    volume = cost_volume(**inputs, aggregation=options.dfd_aggregation, should_stop=should_stop, progress=progress)
    lo, hi = volume.bounds_m[0], min(volume.bounds_m[1], FAR_LIMIT_M)
    inverse, smooth = cost_volume_depth(volume, options.dfd_median_px, options.dfd_smooth_px)
    if options.dfd_polish_px > 1 and bool(smooth.any()):
        inverse = polish_inverse_depth(**inputs, inverse=inverse, smooth=smooth, window=options.dfd_polish_px,
                                       smooth_px=options.dfd_smooth_px, should_stop=should_stop)  # fmt: skip
    return DefocusEstimate(volume, 1.0 / inverse.clamp(1.0 / hi, 1.0 / lo), (lo, hi))


def fit_affine(mapping: AffineDepth, relative: torch.Tensor, depth_m: torch.Tensor, confidence: torch.Tensor) -> None:
    """Start a, b from the least-squares fit depth_m ≈ α·relative + β on the more confident half of the
    pixels (α, β kept inside the affine map's open ranges (0, s_max) and (0, s_min))."""
    mask = (confidence >= torch.quantile(confidence.flatten().float(), 0.5).to(confidence.dtype)).flatten()
    x, y = relative.flatten()[mask].double(), depth_m.flatten()[mask].double()
    design = torch.stack([x, torch.ones_like(x)], dim=1)
    alpha, beta = torch.linalg.lstsq(design, y[:, None]).solution[:, 0].tolist()
    eps = 1e-3
    alpha = min(max(alpha, eps * mapping.s_max), (1 - eps) * mapping.s_max)
    beta = min(max(beta, eps * mapping.s_min), (1 - eps) * mapping.s_min)
    with torch.no_grad():
        mapping.a.fill_(math.log(alpha / (mapping.s_max - alpha)))
        mapping.b.fill_(math.log(beta / (mapping.s_min - beta)))


class ForwardModel:
    """The data term of one solve, per blurred frame: with the AIF's own lens (``aif_blur="model"``) the
    cross-convolution residual g(x_aif, d, N_b) − g(x_b, d, N_aif) (both scatter renders; zero at the true depth of
    a patch of constant depth whatever the PSF), divided per pixel by sqrt(‖h_b‖² + ‖h_aif‖²) at its depth, the
    residual's noise over the images'; with a pinhole AIF (the paper's model) g(x_aif, d, N_b) − x_b. Compared
    inside the border mask, weighted, normalised by the weights, the masked pixels and the channels.

    :meth:`windows` reads the host (the window each render needs); :meth:`residuals` and :meth:`loss` do not, so
    that ``loss(residuals(depth, max_cocs))`` is one graph for ``torch.compile``.
    """

    def __init__(
        self,
        aif: torch.Tensor,
        frames: Sequence[BlurredFrame],
        mask: torch.Tensor,
        options: SolveOptions,
        aif_lens: ThinLens | None = None,
        psf: RadialPSF | None = None,
    ) -> None:
        self.aif, self.frames, self.mask, self.options, self.aif_lens = aif, frames, mask, options, aif_lens
        self.psf = psf if psf is not None else get_psf(options.psf)
        self.normaliser = sum(frame.weight for frame in frames) * float(mask.sum()) * aif.shape[1]
        self.lenses = [f.lens for f in frames] + ([aif_lens] if aif_lens is not None else [])
        self.largest_coc_px = 0.0
        """The widest CoC any render saw, px: where it exceeds the window, :meth:`clamp_note` says so."""

    def clamp_note(self) -> list[str]:
        """One note if any render clamped the PSF to ``max_window``, else none."""
        plan = plan_window(self.largest_coc_px, self.psf, self.options.max_window)
        if not plan.clamped:
            return []
        return [
            f"CoCs reached {self.largest_coc_px:.0f} px but max_window {self.options.max_window} holds "
            f"{plan.coc_cap_px:.0f} px: the PSF was clamped there and those depths are less certain; raise max_window "
            "(odd) or narrow the depth range"
        ]

    def windows(self, depth_m: torch.Tensor, carried: torch.Tensor | None = None) -> tuple[list[float], list[float]]:
        """The largest CoC in pixels (the render window) of each blurred frame's lens and then the AIF's, at the
        depths [1, 1, H, W], and ``carried``'s values (a 1-D tensor of earlier scalars): one read on the host."""
        read = [torch.stack([largest_coc_px(depth_m, lens) for lens in self.lenses]).double()]
        if carried is not None:
            read.append(carried.to(depth_m.device, torch.float64))
        values = torch.cat(read).tolist()
        n = len(self.lenses)
        return values[:n], values[n:]

    def residuals(self, depth_m: torch.Tensor, max_cocs: Sequence[float]) -> list[torch.Tensor]:
        """Every frame's residual [1, C, H, W] at the depths [1, 1, H, W], with the windows of :meth:`windows`;
        InputError (from :func:`render_trusted`) for a depth gone non-finite."""
        o = self.options
        if not all(math.isfinite(c) for c in max_cocs):  # the renders would say so too, after the kernel energy
            raise InputError("depth_m holds non-finite values")
        frame_cocs = max_cocs[: len(self.frames)]
        self.largest_coc_px = max(self.largest_coc_px, *max_cocs)
        if self.aif_lens is not None:
            aif_coc, top = max_cocs[-1], max(max_cocs)
            aif_energy = kernel_energy(self.psf, coc_diameter_px(depth_m, self.aif_lens), top)
        out = []
        for f, max_coc in zip(self.frames, frame_cocs, strict=True):
            rendered = render_trusted(self.aif, depth_m, f.lens, psf=self.psf, max_window=o.max_window,
                                      max_coc_px=max_coc, warn=False)  # fmt: skip
            if self.aif_lens is None:
                out.append(rendered - f.image)
                continue
            seen = render_trusted(f.image, depth_m, self.aif_lens, psf=self.psf, max_window=o.max_window,
                                  max_coc_px=aif_coc, warn=False)  # fmt: skip
            noise = kernel_energy(self.psf, coc_diameter_px(depth_m, f.lens), top) + aif_energy
            out.append((rendered - seen) / noise.sqrt())
        return out

    def evaluate(self, depth_m: torch.Tensor) -> tuple[list[torch.Tensor], torch.Tensor]:
        """Every frame's residual at ``depth_m`` [1, 1, H, W] and their data term (one read on the host)."""
        max_cocs, _ = self.windows(depth_m)
        residuals = self.residuals(depth_m, max_cocs)
        return residuals, self.loss(residuals)

    def loss(self, residuals: Sequence[torch.Tensor]) -> torch.Tensor:
        """Σ_k w_k ‖mask · residual_k‖² / normaliser, a 0-dim tensor."""
        total = sum(f.weight * ((r**2) * self.mask).sum() for f, r in zip(self.frames, residuals, strict=True))
        return total / self.normaliser


def _stopped(aif: torch.Tensor, options: SolveOptions, seconds: float) -> SolveResult:
    """What a solve stopped before it had a depth returns: ``stopped`` set, nothing to write."""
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
        timings={"cost_volume_s": seconds, "total_s": seconds},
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
    focus = frames[0].lens.focus_distance_m
    if any(frame.lens.focus_distance_m != focus for frame in frames):
        raise InputError("all blurred frames must share one focus distance")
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
    """
    start = time.perf_counter()
    # 1. Check the inputs: aif and frames [1, C, H, W], finite, one focus distance.
    modelled_aif = _check_inputs(aif, frames, options, aif_lens)
    device = aif.device

    # 2. Initialise: the cost volume's depth [1, 1, H, W] (the weight-free start, or init "dfd"), the prior's
    #    parameters (z_T [1, 4, h, w], or the correction grid over the cost volume's start) and the depth mapping
    #    (a, b for an affine prior), the optimiser, the forward model.
    estimate, cost_volume_s = None, 0.0
    weight_free = not prior.affine
    if weight_free or options.init == "dfd":

        def hypothesis_done(done: int, total: int) -> None:
            if progress is not None:
                progress(Progress(done, total, None, None, None, time.perf_counter() - start, COST_VOLUME_STAGE))

        try:
            estimate = estimate_depth(aif, frames, options, modelled_aif, should_stop, hypothesis_done)
        except Stopped:
            return _stopped(aif, options, time.perf_counter() - start)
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
    optimiser = torch.optim.Adam(groups)
    fixed_relative = None
    if options.fix_latent:
        with torch.no_grad():
            fixed_relative = prior.relative_depth()

    shape = (aif.shape[-2], aif.shape[-1])
    psf = get_psf(options.psf)  # resolved once: every render and kernel below takes this one
    border = _auto_border(mapping, frames, psf, options, shape) if options.border_px is None else options.border_px
    model = ForwardModel(aif, frames, _border_mask(shape, border, device), options, modelled_aif, psf)

    setup_s = time.perf_counter() - start - cost_volume_s
    iterations = planned_iterations(options, weight_free)
    record = _Iterates(options, weight_free, iterations, progress, start)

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
            residuals, data = model.evaluate(depth)
            final_loss = float(data + prior.regulariser())
        confidence = confidence_map(depth, frames, residuals, options)
        if estimate is not None:  # the cost curve's own confidence: low where the scene is textureless
            cues = estimate.volume.confidence
            curve = cues / torch.quantile(cues.flatten().float(), 0.95).clamp_min(1e-12)
            confidence = torch.sqrt(confidence * curve.clamp(0.0, 1.0))
        confidence = confidence * identifiable(depth, frames)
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
        ),
        initial_depth_m=None if estimate is None else estimate.depth_m[0, 0].float().cpu().numpy(),
        options=asdict(options),
        stopped=stopped,
        notes=[*(estimate.volume.notes if estimate is not None else ()), *model.clamp_note()],
    )
