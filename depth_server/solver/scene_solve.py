"""Solve one scene: pick its frames, build the prior, run the solver, and score the depth against the scene's
reference beside the baselines a sceptic asks for. Nothing is written here (:mod:`depth_server.solve_job` writes a
result folder)."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch

from defocus_common.errors import InputError
from defocus_common.lens import airy_diameter_px
from defocus_common.scene import FrameInfo, Scene, SceneInfo, reference_name
from defocus_common.solve_options import Progress, SolveOptions, SolveRequest
from depth_server.evaluation.alignment import AlignedDepth, align_for_metrics
from depth_server.evaluation.metrics import DepthMetrics, depth_metrics, valid_mask
from depth_server.optics.diffraction import Diffraction
from depth_server.prior.base import DepthPrior
from depth_server.prior.models import ModelCache
from depth_server.solver import volume_tiles
from depth_server.solver.defocus_depth import estimate_depth
from depth_server.solver.frames import BlurredFrame, DefocusInputs, Stopped
from depth_server.solver.hypotheses import resolved_side, widest_coc_px
from depth_server.solver.self_calibration import BracketCalibration, calibrate_bracket, too_small_to_calibrate
from depth_server.solver.solve import SolveResult, solve, stopped_result


@dataclass
class SceneSolve:
    result: SolveResult
    frames: list[FrameInfo]
    metrics: DepthMetrics | None
    prior: str
    metrics_view: str | None = None
    """Where the metrics were computed: "aif" (RealSense depth registered to the AIF frame) or "realsense"
    (the prediction reprojected into the RealSense through the rig calibration)."""
    unscored_reason: str | None = None
    aligned: AlignedDepth | None = None
    """Prediction and reference in the view the metrics were computed in."""
    baselines: dict[str, DepthMetrics] = field(default_factory=dict)
    """The same metrics for the baselines (:func:`baseline_metrics`), on the same pixels."""
    warnings: list[str] = field(default_factory=list)
    """What the reference shows is wrong with the prediction (:func:`score_warnings`)."""
    reference: str = "RealSense"
    """What took the reference depth (:func:`reference_name`), as the scores and the report name it."""
    calibration: BracketCalibration | None = None
    """Each blurred frame's gain, vignetting and pose as measured (None when off or ``calibration_skipped``)."""
    calibration_skipped: str | None = None
    """Why the self-calibration did not run on frames it was asked for (too small), also among the notes."""

    @property
    def frame_warnings(self) -> list[str]:
        """What may be wrong with the frames themselves (a camera that moved, an implausible gain, a scene that
        straddles the focus without a focus-stepped frame)."""
        return [*([] if self.calibration is None else self.calibration.warnings), *self.result.warnings]


def _tensor(image: np.ndarray, device: torch.device) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None].to(device)


def resolve_device(device: str) -> torch.device:
    """A torch device, with a clear error when CUDA is asked for and absent."""
    try:
        resolved = torch.device(device)
    except RuntimeError:
        raise InputError(f"device must be cpu, cuda or cuda:N, got {device!r}") from None
    if resolved.type == "cuda" and not torch.cuda.is_available():
        raise InputError(f"device {device!r} was asked for, but torch sees no CUDA GPU on this machine")
    return resolved


def build_prior(
    request: SolveRequest,
    aif: torch.Tensor,
    empty_text_embedding: torch.Tensor | None = None,
    models: ModelCache | None = None,
) -> DepthPrior:
    """The prior ``request`` names, built for this AIF image [1, 3, H, W]; its model components from ``models``
    (loaded there once per weights and device), or loaded for this call alone."""
    if request.prior == "none":
        from depth_server.prior.smooth import SmoothDepthPrior

        return SmoothDepthPrior(*aif.shape[-2:], device=aif.device)
    from depth_server.prior.marigold import WEIGHTS_HELP, MarigoldLCMPrior, MarigoldWeightsError, load_marigold

    if not request.marigold:
        raise MarigoldWeightsError(f"--prior marigold-lcm needs --marigold PATH_OR_ID. {WEIGHTS_HELP}")
    if models is None:
        components = load_marigold(request.marigold, device=aif.device, empty_text_embedding=empty_text_embedding)
    else:
        components = models.marigold(request.marigold, aif.device, empty_text_embedding=empty_text_embedding)
    options = request.options
    return MarigoldLCMPrior(
        components, aif, processing_resolution=request.processing_resolution, lr=options.lr_latent, seed=options.seed
    )


def solve_scene(
    scene: Scene,
    request: SolveRequest = SolveRequest(),
    *,
    device: str = "cpu",
    progress: Callable[[Progress], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    empty_text_embedding: torch.Tensor | None = None,
    models: ModelCache | None = None,
) -> SceneSolve:
    """Solve one scene; metrics too when it carries RealSense depth registered to the AIF view, or in the
    RealSense's own view together with a rig calibration (:mod:`depth_server.evaluation.alignment`)."""
    frames, weights = request.frames_of(scene.info)
    stepped, stepped_note = _focus_stepped(scene.info, frames)
    if stepped is not None:  # after the bracket's frames: it tells the sides of focus apart
        frames, weights = [*frames, stepped], [*weights, 1.0]
    torch_device = resolve_device(device)
    aif = _tensor(scene.aif_image, torch_device)
    aif_lens = scene.info.lens.at(scene.info.aif.optics_f_number)
    images = [scene.image(f) for f in frames]
    calibration, skipped, started = None, None, time.perf_counter()
    if request.options.self_calibrate == "on":
        side = resolved_side(request.options.side, stepped is not None)
        widest = widest_coc_px([scene.info.lens.at(f.optics_f_number) for f in (scene.info.aif, *frames)],
                               side, request.options.dfd_near_m, request.options.dfd_far_m)  # fmt: skip
        skipped = too_small_to_calibrate(scene.aif_image.shape[:2], widest)
    if request.options.self_calibrate == "on" and skipped is None:
        refocused = frozenset(f.file for f in frames if f.focus_step is not None)
        try:
            calibration = calibrate_bracket(scene.aif_image, [(f.file, f.f_number, scene.image(f)) for f in frames],
                                            widest, scene.info.aif.f_number, refocused, should_stop)  # fmt: skip
        except Stopped:  # asked to stop before the solve began: nothing is an answer
            stopped = stopped_result(aif, request.options, time.perf_counter() - started, "self_calibration_s")
            return SceneSolve(result=stopped, frames=frames, metrics=None, prior=request.prior,
                              reference=reference_name(scene.info))  # fmt: skip
        kept = [i for i, image in enumerate(calibration.images) if image is not None]
        frames, weights = [frames[i] for i in kept], [weights[i] for i in kept]
        images = [calibration.images[i] for i in kept]
    calibrated_s = time.perf_counter() - started
    observations = [
        BlurredFrame(_tensor(image, torch_device), scene.info.lens.at(f.optics_f_number), w, f.file, f.focus_step,
                     recorded_focus_m(scene.info.extra, f.file) if f.focus_step else None)
        for f, w, image in zip(frames, weights, images, strict=True)
    ]  # fmt: skip
    prior = build_prior(request, aif, empty_text_embedding, models)
    diffraction, diffraction_note = scene_diffraction(scene.info, request.options)
    result = solve(aif, observations, prior, request.options, progress, aif_lens=aif_lens, should_stop=should_stop,
                   diffraction=diffraction)  # fmt: skip
    result.notes.append(diffraction_note)
    if stepped_note is not None:
        result.notes.append(stepped_note)
    if calibration is not None:
        result.timings["self_calibration_s"] = calibrated_s
    if skipped is not None:
        result.notes.append(skipped)
    outliers = None if calibration is None else calibration.outliers()
    if outliers is not None:  # a subject that moved between the frames: its depth is not what they measured
        result.confidence = np.where(outliers, 0.0, result.confidence).astype(np.float32)
    solved = SceneSolve(
        result=result, frames=frames, metrics=None, prior=request.prior, reference=reference_name(scene.info),
        calibration=calibration, calibration_skipped=skipped,
    )  # fmt: skip
    if scene.realsense_depth_m is not None and not result.stopped:
        aligned = align_for_metrics(result.depth_m, scene.info, scene.realsense_depth_m)
        if aligned is None:
            solved.unscored_reason = "the RealSense depth is in its own view and the scene carries no rig calibration"
            return solved
        lo, hi = request.eval_range_m
        solved.metrics = depth_metrics(aligned.pred_m, aligned.reference_m, min_depth_m=lo, max_depth_m=hi)
        solved.metrics_view = aligned.view
        solved.aligned = aligned
        started = time.perf_counter()
        try:
            bracket = [o for o in observations if o.focus_step is None]  # the classic method has one focus
            classic_depth, classic_name = classic_baseline(aif, bracket, request.options, should_stop)
        except Stopped:  # asked to stop while scoring: the solve as a whole stopped, nothing is an answer
            result.stopped = True
            solved.metrics = solved.aligned = None
            return solved
        result.timings["classic_dfd_s"] = time.perf_counter() - started
        depths = {classic_name: classic_depth}
        if result.initial_depth_m is not None and result.iterations_run:  # else it is the prediction itself
            depths[COST_VOLUME_BASELINE] = result.initial_depth_m
        solved.baselines = baseline_metrics(aligned, depths, scene, lo, hi)
        solved.warnings = score_warnings(solved, request, scene, aligned, lo, hi)
    return solved


def recorded_focus_m(extra: dict[str, Any], file: str) -> float | None:
    """The focus distance (m) the body recorded in the EXIF of the frame stored as ``file``, from the capture record
    in scene.json's fields beyond the format (``extra``; unvalidated: anything but a positive finite number is
    None)."""
    capture = extra.get("capture")
    records = capture.get("frames") if isinstance(capture, dict) else None
    for record in records if isinstance(records, list) else []:
        if isinstance(record, dict) and record.get("file") == file and isinstance(record.get("exif"), dict):
            value = record["exif"].get("focus_distance_m")
            number = isinstance(value, int | float) and not isinstance(value, bool)
            return float(value) if number and math.isfinite(value) and value > 0 else None
    return None


def _focus_stepped(info: SceneInfo, frames: list[FrameInfo]) -> tuple[FrameInfo | None, str | None]:
    """The scene's focus-stepped frame where one of the ``frames`` solved has its aperture (it is read against the
    frame that differs from it in the focus alone), else None and why it was left out."""
    stepped = info.focus_stepped
    if stepped is None or any(f.f_number == stepped.f_number for f in frames):
        return stepped, None
    solved = ", ".join(f"f/{f.f_number:g}" for f in frames)
    return None, (f"the focus-stepped frame (f/{stepped.f_number:g}) was left out: none of the frames solved "
                  f"({solved}) has its aperture, so the sides of the focus were not told apart")  # fmt: skip


def scene_diffraction(info: SceneInfo, options: SolveOptions) -> tuple[Diffraction | None, str]:
    """The diffraction the solve models (``options.diffraction``; auto: as ``info`` says its frames have it), and a
    note that says which and why."""
    on = info.diffraction if options.diffraction == "auto" else options.diffraction == "on"
    why = ("the scene's frames carry it" if info.diffraction else "the scene says its frames have none") if (
        options.diffraction == "auto") else f"--diffraction {options.diffraction}"  # fmt: skip
    if not on:
        return None, f"diffraction not modelled ({why})"
    aif = info.aif.optics_f_number
    widest = airy_diameter_px(aif, info.lens.pixel_pitch_m)
    return Diffraction(info.lens.pixel_pitch_m, aif), (
        f"diffraction modelled in every frame's PSF ({why}): the Airy pattern of f/{aif:.3g} is {widest:.2f} px wide "
        f"to its first zero in green at {info.lens.pixel_pitch_m * 1e6:.3g} µm"
    )


FLAT_BASELINE = "flat plane at the reference's median depth"
CLASSIC_BASELINE = "classic DfD: the cost volume with the AIF taken as sharp"
HALF_RESOLUTION = ", at half resolution"
CLASSIC_HALF_PIXELS = 1_200_000  # from this size the classic baseline is solved at half resolution
COST_VOLUME_BASELINE = "the cost volume alone"


def classic_options(options: SolveOptions) -> SolveOptions:
    """The simplest classic depth from defocus, for a baseline: the cost volume of :func:`estimate_depth` with the
    AIF taken as a pinhole image (the paper's model), a box window and no median over the depth."""
    return replace(options, aif_blur="ignore", dfd_aggregation="box", dfd_median_px=1)


def classic_baseline(
    aif: torch.Tensor, bracket: list[BlurredFrame], options: SolveOptions, should_stop: Callable[[], bool] | None
) -> tuple[np.ndarray, str]:
    """The classic baseline's depth [H, W] (m, at the AIF's resolution) and its name: on a frame of
    CLASSIC_HALF_PIXELS or more solved at half resolution (2×2 bins, the pitch doubled) and scaled up, and named so."""
    h, w = aif.shape[-2:]
    half = h * w >= CLASSIC_HALF_PIXELS
    inputs = DefocusInputs(aif, tuple(bracket), None)
    if half:
        inputs = volume_tiles.halved(inputs)
    depth = estimate_depth(inputs.aif, list(inputs.frames), classic_options(options), None, should_stop).depth_m
    if half:
        depth = volume_tiles.upsampled(depth, h, w)
    return depth[0, 0].float().cpu().numpy(), CLASSIC_BASELINE + (HALF_RESOLUTION if half else "")


def baseline_metrics(
    aligned: AlignedDepth, depths: dict[str, np.ndarray], scene: Scene, lo: float, hi: float
) -> dict[str, DepthMetrics]:
    """What a sceptic compares the prediction with, on the same pixels and in the same view: a flat plane at
    the reference's median depth, then each of ``depths`` ([H, W] metres in the AIF view, by name)."""
    valid = valid_mask(aligned.pred_m, aligned.reference_m, lo, hi)
    if not valid.any():
        return {}
    flat = np.where(aligned.pred_m > 0, np.float32(np.median(aligned.reference_m[valid])), 0.0).astype(np.float32)
    out = {FLAT_BASELINE: depth_metrics(flat, aligned.reference_m, min_depth_m=lo, max_depth_m=hi)}
    for name, depth_m in depths.items():
        other = align_for_metrics(depth_m, scene.info, scene.realsense_depth_m)
        if other is not None:
            out[name] = depth_metrics(other.pred_m, other.reference_m, min_depth_m=lo, max_depth_m=hi)
    return out


def score_warnings(
    solved: SceneSolve, request: SolveRequest, scene: Scene, aligned: AlignedDepth, lo: float, hi: float
) -> list[str]:
    """Plain warnings where the reference shows the prediction cannot be trusted: it does not beat the flat plane,
    or (prior none) most of the reference lies on the other side of the focus distance from ``--side``."""
    out = []
    m, flat = solved.metrics, solved.baselines.get(FLAT_BASELINE)
    if m is not None and flat is not None and m.abs_rel >= flat.abs_rel:
        out.append(
            f"this depth does not beat a flat plane at the reference's median depth (AbsRel {m.abs_rel:.3f} against "
            f"the plane's {flat.abs_rel:.3f}): do not use it as metric depth"
        )
    if request.prior == "none":
        valid = valid_mask(aligned.pred_m, aligned.reference_m, lo, hi)
        focus = scene.info.lens.focus_distance_m
        nearer = float((aligned.reference_m[valid] < focus).mean()) if valid.any() else 0.0
        side = resolved_side(request.options.side, any(f.role == "focus_step" for f in solved.frames))
        if (side == "far" and nearer > 0.5) or (side == "near" and nearer < 0.5):
            share, where, other = (nearer, "nearer", "near") if side == "far" else (1 - nearer, "farther", "far")
            out.append(
                f"{share:.0%} of the reference depth lies {where} than the focus distance {focus:g} m, but the solve "
                f"took the scene to lie on the {side} side (--side {request.options.side}): an aperture bracket alone "
                f"cannot tell the sides apart; solve again with --side {other}, or add a focus-stepped frame"
            )
    return out
