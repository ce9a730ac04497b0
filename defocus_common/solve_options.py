"""Solve settings shared by every side: the offline CLI, the service and the capture agent's client.

Pure Python (no torch), so that the agent can parse and send the same options the server solves with.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

from defocus_common.cli_args import numbers
from defocus_common.scene import FrameInfo, SceneInfo

PRIORS = ("none", "marigold-lcm")
PSF_NAMES = ("disc", "gaussian")
SIDES = ("far", "near")
AIF_BLUR = ("model", "ignore")
AGGREGATIONS = ("box", "guided")
INITS = ("dfd", "paper")


@dataclass(frozen=True)
class SolveOptions:
    """Solver settings; the defaults are the paper's.

    Attributes:
        iterations: Adam steps (paper: 200).
        lr_latent: learning rate of z_T (paper: 1.5e-3).
        lr_scale: learning rate of a and b (paper: 5e-3).
        s_min, s_max: scene bounds in metres (paper: 1.49, 3.5). For the affine map they bound the
            offset and the scale (prior ``none`` takes its range from ``dfd_near_m`` and ``dfd_far_m``).
        psf: ``"disc"`` or ``"gaussian"``.
        max_window: largest PSF window in pixels (odd; paper: 63).
        fix_latent: optimise a and b only, z_T fixed (the paper's ablation).
        side: ``"far"`` or ``"near"`` of the focus distance, for prior ``none``.
        early_stop_rel: stop when the loss improved by less than this fraction over
            ``early_stop_patience`` iterations; None runs every iteration.
        border_px: frame margin left out of the loss (zero-flux borders of the model); None = the
            support radius of the largest CoC the depth bounds allow, capped by the window and by
            1/8 of the frame's shorter side.
        seed: seeds z_T's initialisation; runs are deterministic on the CPU.
        confidence_ref_m: depth uncertainty at which the confidence is 0.5.
        aif_blur: ``"model"`` — the AIF's own defocus is in the forward model (each blurred frame is the
            AIF blurred by the relative PSF); ``"ignore"`` — the AIF is a pinhole image (the paper).
        dfd_near_m, dfd_far_m: depth range of the weight-free estimator (prior ``none``); None = from the
            focus distance to infinity on the ``side`` chosen.
        dfd_aggregation: how the cost volume aggregates matching costs: ``"box"`` or ``"guided"``.
        dfd_refine: prior ``none``: after the cost volume, run ``iterations`` steps of the exact scatter
            model on a smooth correction (best iterate kept, early stop on by default). Off by default: on
            the benchmark frames it lowered the loss but not the depth error (bench/dfd_bench.py).
        init: the affine map's start (prior ``marigold-lcm``): ``"dfd"`` — a, b from a least-squares fit of
            the prior's first depth to the cost volume's on its confident pixels; ``"paper"`` — a = b = 0.
    """

    iterations: int = 200
    lr_latent: float = 1.5e-3
    lr_scale: float = 5e-3
    s_min: float = 1.49
    s_max: float = 3.5
    psf: str = "disc"
    max_window: int = 63
    fix_latent: bool = False
    side: str = "far"
    early_stop_rel: float | None = None
    early_stop_patience: int = 20
    border_px: int | None = None
    seed: int = 0
    confidence_ref_m: float = 0.05
    aif_blur: str = "model"
    dfd_near_m: float | None = None
    dfd_far_m: float | None = None
    dfd_aggregation: str = "box"
    dfd_refine: bool = False
    init: str = "dfd"

    def __post_init__(self) -> None:
        def positive(name: str) -> None:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"SolveOptions.{name} must be finite and > 0, got {value!r}")

        for name in ("lr_latent", "lr_scale", "s_min", "s_max", "confidence_ref_m"):
            positive(name)
        if self.s_min >= self.s_max:
            raise ValueError(f"SolveOptions.s_min must be < s_max, got s_min={self.s_min} ≥ s_max={self.s_max}")
        if not isinstance(self.iterations, int) or self.iterations < 1:
            raise ValueError(f"SolveOptions.iterations must be an integer ≥ 1, got {self.iterations!r}")
        if not isinstance(self.max_window, int) or self.max_window < 1 or self.max_window % 2 == 0:
            raise ValueError(f"SolveOptions.max_window must be an odd integer ≥ 1, got {self.max_window!r}")
        if self.psf not in PSF_NAMES:
            raise ValueError(f"SolveOptions.psf must be one of {PSF_NAMES}, got {self.psf!r}")
        if self.side not in SIDES:
            raise ValueError(f"SolveOptions.side must be one of {SIDES}, got {self.side!r}")
        if self.early_stop_rel is not None and not (0 < self.early_stop_rel < 1):
            raise ValueError(f"SolveOptions.early_stop_rel must be in (0, 1) or None, got {self.early_stop_rel!r}")
        if self.early_stop_patience < 1:
            raise ValueError(f"SolveOptions.early_stop_patience must be ≥ 1, got {self.early_stop_patience!r}")
        if self.border_px is not None and self.border_px < 0:
            raise ValueError(f"SolveOptions.border_px must be ≥ 0 or None, got {self.border_px!r}")
        if self.aif_blur not in AIF_BLUR:
            raise ValueError(f"SolveOptions.aif_blur must be one of {AIF_BLUR}, got {self.aif_blur!r}")
        if self.init not in INITS:
            raise ValueError(f"SolveOptions.init must be one of {INITS}, got {self.init!r}")
        if self.dfd_aggregation not in AGGREGATIONS:
            raise ValueError(
                f"SolveOptions.dfd_aggregation must be one of {AGGREGATIONS}, got {self.dfd_aggregation!r}"
            )
        for name in ("dfd_near_m", "dfd_far_m"):
            if getattr(self, name) is not None:
                positive(name)
        if self.dfd_near_m is not None and self.dfd_far_m is not None and self.dfd_near_m >= self.dfd_far_m:
            raise ValueError(f"SolveOptions.dfd_near_m must be < dfd_far_m, got {self.dfd_near_m} ≥ {self.dfd_far_m}")


@dataclass(frozen=True)
class SolveRequest:
    """What to solve a scene with: solver options, prior and frame selection.

    Attributes:
        options: the solver's settings.
        prior: ``"none"`` or ``"marigold-lcm"``.
        marigold: Marigold-LCM weights (local folder or hub id), for offline solves; the service uses its own.
        processing_resolution: Marigold's long edge; None = the checkpoint's default.
        blurred: f-numbers of the blurred frames to fit, ``"all"``, or None (the one nearest f/8).
        blurred_weights: loss weight per selected blurred frame (None = equal).
        eval_range_m: valid reference depths for the metrics.
    """

    options: SolveOptions = field(default_factory=SolveOptions)
    prior: str = "none"
    marigold: str | None = None
    processing_resolution: int | None = None
    blurred: tuple[float, ...] | str | None = None
    blurred_weights: tuple[float, ...] | None = None
    eval_range_m: tuple[float, float] = (1e-3, math.inf)

    def __post_init__(self) -> None:
        if self.prior not in PRIORS:
            raise ValueError(f"prior must be one of {PRIORS}, got {self.prior!r}")
        if isinstance(self.blurred, str) and self.blurred != "all":
            raise ValueError(f"blurred must be f-numbers or 'all', got {self.blurred!r}")
        if self.processing_resolution is not None and self.processing_resolution < 8:
            raise ValueError(f"processing_resolution must be ≥ 8, got {self.processing_resolution}")
        lo, hi = self.eval_range_m
        if not (0 <= lo < hi):
            raise ValueError(f"eval range must satisfy 0 ≤ min < max, got {lo} and {hi}")

    def frames_of(self, info: SceneInfo) -> tuple[list[FrameInfo], list[float]]:
        """The blurred frames of ``info`` this request fits, and their loss weights. ValueError names what
        the scene lacks — checked by the client before it uploads, and by the server before it solves."""
        frames = select_blurred(info, self.blurred)
        weights = self.blurred_weights
        if weights is not None and len(weights) != len(frames):
            raise ValueError(f"blurred_weights has {len(weights)} weights for {len(frames)} blurred frames")
        return frames, list(weights) if weights is not None else [1.0] * len(frames)


PAPER_BEST_F_NUMBER = 8.0
"""The blurred frame fitted by default is the one nearest this f-number (in stops)."""


def select_blurred(info: SceneInfo, f_numbers: Sequence[float] | str | None) -> list[FrameInfo]:
    """The blurred frames to fit: ``None`` — the one nearest f/8 (the paper's best); ``"all"``; or by f-number."""
    blurred = list(info.blurred)
    if not blurred:
        raise ValueError("the scene has no blurred frame: it needs one besides the aif frame")
    have = ", ".join(f"f/{f.f_number:g}" for f in blurred)
    if f_numbers is None:
        return [min(blurred, key=lambda f: (abs(math.log(f.f_number / PAPER_BEST_F_NUMBER)), f.f_number))]
    if f_numbers == "all":
        return blurred
    chosen = []
    for n in f_numbers:
        match = [f for f in blurred if math.isclose(f.f_number, float(n), rel_tol=1e-6)]
        if not match:
            raise ValueError(f"blurred: the scene has no blurred frame at f/{float(n):g}; it has {have}")
        chosen.append(match[0])
    return chosen


def _odd_window(text: str) -> int:
    value = int(text)
    if value < 1 or value % 2 == 0:
        raise argparse.ArgumentTypeError(f"must be an odd integer ≥ 1, got {value}")
    return value


def _blurred(text: str) -> str | tuple[float, ...]:
    return "all" if text == "all" else numbers(text)


def add_solve_arguments(parser: argparse.ArgumentParser, *, marigold_path: bool = True) -> None:
    """The solve options, the same on every command that solves or submits a solve."""
    defaults = SolveOptions()
    group = parser.add_argument_group("solve options (defaults: the paper's)")
    group.add_argument("--prior", choices=PRIORS, default="none", help="depth prior (none: defocus alone)")
    if marigold_path:
        group.add_argument("--marigold", metavar="PATH_OR_ID", help="Marigold-LCM weights: local folder or hub id")
    group.add_argument("--processing-resolution", type=int, help="Marigold's long edge (default: the checkpoint's)")
    group.add_argument(
        "--blurred",
        type=_blurred,
        help="f-numbers of the blurred frames to fit, e.g. 8,4, or 'all' (default: nearest f/8)",
    )
    group.add_argument("--blurred-weights", type=numbers, help="loss weight per blurred frame, e.g. 1,0.5")
    group.add_argument("--iterations", type=int, default=defaults.iterations, help="Adam steps")
    group.add_argument("--lr-latent", type=float, default=defaults.lr_latent, help="learning rate of the latent")
    group.add_argument("--lr-scale", type=float, default=defaults.lr_scale, help="learning rate of a and b")
    group.add_argument("--s-min", type=float, default=defaults.s_min, help="scene bound s_min, m")
    group.add_argument("--s-max", type=float, default=defaults.s_max, help="scene bound s_max, m")
    group.add_argument("--psf", choices=PSF_NAMES, default=defaults.psf, help="point spread function")
    group.add_argument(
        "--max-window", type=_odd_window, default=defaults.max_window, help="largest PSF window, odd, px"
    )
    group.add_argument("--fix-latent", action="store_true", help="optimise a and b only (the paper's ablation)")
    group.add_argument("--side", choices=SIDES, default=defaults.side, help="side of focus, prior none")
    group.add_argument("--early-stop", type=float, metavar="REL", help="stop on a relative-loss plateau below REL")
    group.add_argument(
        "--aif-blur",
        choices=AIF_BLUR,
        default=defaults.aif_blur,
        help="model: the AIF's own defocus is in the forward model; ignore: the paper's pinhole AIF",
    )
    group.add_argument("--dfd-near-m", type=float, help="prior none: nearest depth (default: the focus distance)")
    group.add_argument("--dfd-far-m", type=float, help="prior none: farthest depth (default: infinity)")
    group.add_argument(
        "--dfd-aggregation", choices=AGGREGATIONS, default=defaults.dfd_aggregation, help="cost aggregation, prior none"
    )
    group.add_argument(
        "--dfd-refine", action="store_true", help="prior none: refine the cost volume's depth through the scatter model"
    )
    group.add_argument(
        "--init",
        choices=INITS,
        default=defaults.init,
        help="marigold-lcm: start a, b from the cost volume's depth (dfd) or at 0 (paper)",
    )
    group.add_argument("--seed", type=int, default=defaults.seed, help="seed of the initial latent")
    group.add_argument("--eval-min-m", type=float, default=1e-3, help="metrics: nearest valid reference depth, m")
    group.add_argument("--eval-max-m", type=float, default=math.inf, help="metrics: farthest valid reference depth, m")


def solve_request_from_args(args: argparse.Namespace) -> SolveRequest:
    """A SolveRequest from arguments declared by :func:`add_solve_arguments`; ValueError names a bad one."""
    options = SolveOptions(
        iterations=args.iterations,
        lr_latent=args.lr_latent,
        lr_scale=args.lr_scale,
        s_min=args.s_min,
        s_max=args.s_max,
        psf=args.psf,
        max_window=args.max_window,
        fix_latent=args.fix_latent,
        side=args.side,
        early_stop_rel=args.early_stop,
        seed=args.seed,
        aif_blur=args.aif_blur,
        dfd_near_m=args.dfd_near_m,
        dfd_far_m=args.dfd_far_m,
        dfd_aggregation=args.dfd_aggregation,
        dfd_refine=args.dfd_refine,
        init=args.init,
    )
    blurred = args.blurred
    return SolveRequest(
        options=options,
        prior=args.prior,
        marigold=getattr(args, "marigold", None),
        processing_resolution=args.processing_resolution,
        blurred=blurred,
        blurred_weights=None if args.blurred_weights is None else tuple(args.blurred_weights),
        eval_range_m=(args.eval_min_m, args.eval_max_m),
    )
