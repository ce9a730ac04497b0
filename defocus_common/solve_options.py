"""Solve settings shared by every side: the offline CLI, the service and the capture agent's client.

Pure Python (no torch), so that the agent can parse and send the same options the server solves with.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from typing import Any

from defocus_common import validate
from defocus_common.errors import InputError
from defocus_common.scene import FrameInfo, SceneInfo

PRIORS = ("none", "marigold-lcm")
PSF_NAMES = ("disc", "gaussian")
SIDES = ("auto", "far", "near")
AIF_BLUR = ("model", "ignore")
AGGREGATIONS = ("box", "guided")
INITS = ("dfd", "paper")
ON_OFF = ("on", "off")
AUTO_ON_OFF = ("auto", "on", "off")


EVAL_RANGE_M = (1e-3, math.inf)
"""The reference depths (m) the metrics count by default: every measured one."""


@dataclass(frozen=True)
class Spec:
    """What a solve option is, beside its default: its help (with the paper's value), unit and bounds. The CLI
    flags, the wire mapping and the validation all follow from these
    (:func:`defocus_common.cli.solve_flags.add_solve_arguments`, :func:`defocus_common.wire.request_to_proto`,
    :meth:`SolveOptions.__post_init__`).

    Attributes:
        kind: bool, int, float or str. None is allowed when the default is None.
        minimum, maximum: bounds, inclusive unless ``open_min``/``open_max``.
        choices: the allowed strings.
        odd: an odd integer.
        flag: the command-line flag where it is not ``--`` + the name with dashes.
    """

    help: str
    kind: type
    optional: bool = False
    unit: str = ""
    minimum: float | None = None
    maximum: float | None = None
    open_min: bool = False
    open_max: bool = False
    choices: tuple[str, ...] | None = None
    odd: bool = False
    flag: str | None = None

    def check(self, name: str, value: Any) -> None:
        """Raise ValueError naming ``SolveOptions.name`` and the bound it breaks."""
        where = f"SolveOptions.{name}"
        if value is None:
            if not self.optional:
                raise InputError(f"{where} must be set, got None")
            return
        if self.kind is bool:
            validate.boolean(value, where)
            return
        if self.kind is str:
            if value not in (self.choices or ()):
                raise InputError(f"{where} must be one of {self.choices}, got {value!r}")
            return
        validate.number(value, where, minimum=self.minimum, maximum=self.maximum, open_min=self.open_min,
                        open_max=self.open_max, integer=self.kind is int)  # fmt: skip
        if self.odd and value % 2 == 0:
            raise InputError(f"{where} must be an odd integer {self.bounds()}, got {value!r}")

    def bounds(self) -> str:
        """The bounds in words (:func:`defocus_common.validate.bounds_text`), "any value" without any."""
        return validate.bounds_text(self.minimum, self.maximum, open_min=self.open_min, open_max=self.open_max) or (
            "any value"
        )


def option(default: Any, help: str, *, kind: type | None = None, **spec: Any) -> Any:
    """A SolveOptions field: its default and its :class:`Spec` (``kind`` from the default unless it is None)."""
    kind = kind or type(default)
    return field(default=default, metadata={"spec": Spec(help, kind, optional=default is None, **spec)})


POSITIVE = {"minimum": 0.0, "open_min": True}


@dataclass(frozen=True)
class SolveOptions:
    """Solver settings; the defaults are the paper's. Each field's meaning, unit and bounds are its
    :class:`Spec` (``SolveOptions.spec(name)``), from which the CLI, the wire form and the checks follow."""

    iterations: int = option(200, "Adam steps (paper: 200)", minimum=1)
    lr_latent: float = option(1.5e-3, "learning rate of the latent z_T (paper: 1.5e-3)", **POSITIVE)
    lr_scale: float = option(5e-3, "learning rate of a and b (paper: 5e-3)", **POSITIVE)
    s_min: float = option(1.49, "scene bound s_min: bounds the affine map's offset (paper: 1.49)", unit="m",
                          **POSITIVE)  # fmt: skip
    s_max: float = option(3.5, "scene bound s_max: bounds the affine map's scale (paper: 3.5)", unit="m", **POSITIVE)
    psf: str = option("disc", "point spread function", choices=PSF_NAMES)
    max_window: int = option(63, "largest PSF window, odd (paper: 63)", unit="px", minimum=1, odd=True)
    fix_latent: bool = option(False, "optimise a and b only, z_T fixed (the paper's ablation)")
    side: str = option(
        "auto",
        "the side of the focus distance the scene lies on; auto: each pixel's own where the "
        "scene has a focus-stepped frame, else far",
        choices=SIDES,
    )
    early_stop_rel: float | None = option(
        None, "stop when the loss improved by less than this fraction over --early-stop-patience iterations",
        kind=float, minimum=0.0, maximum=1.0, open_min=True, open_max=True, flag="--early-stop",
    )  # fmt: skip
    early_stop_patience: int = option(20, "iterations an early-stop plateau is measured over", minimum=1)
    border_px: int | None = option(
        None, "frame margin left out of the loss (default: the support of the largest CoC the depth bounds allow, "
        "at most the window and 1/8 of the shorter side)", kind=int, unit="px", minimum=0,
    )  # fmt: skip
    seed: int = option(0, "seed of z_T's initialisation (CPU runs are deterministic)")
    confidence_ref_m: float = option(0.05, "depth uncertainty at which the confidence is 0.5", unit="m", **POSITIVE)
    aif_blur: str = option(
        "model", "model: the AIF's own defocus is in the forward model; ignore: the paper's pinhole AIF",
        choices=AIF_BLUR,
    )  # fmt: skip
    dfd_near_m: float | None = option(
        None, "prior none: nearest depth (default: the focus distance)", kind=float, unit="m", **POSITIVE
    )
    dfd_far_m: float | None = option(
        None, "prior none: farthest depth (default: infinity)", kind=float, unit="m", **POSITIVE
    )
    dfd_aggregation: str = option("box", "prior none: how the cost volume aggregates costs", choices=AGGREGATIONS)
    dfd_median_px: int = option(
        41, "prior none: the separable median over the cost volume's depth, odd (larger: quieter surfaces, softer "
        "depth edges)", unit="px", minimum=1, maximum=161, odd=True,
    )  # fmt: skip
    dfd_smooth_px: int = option(
        121, "prior none: a wider median, taken where the depth is smooth at its scale (where it fits the depth "
        "nearly as well as the --dfd-median-px one: within 1.3×), odd; at most --dfd-median-px turns it off",
        unit="px", minimum=1, maximum=481, odd=True,
    )  # fmt: skip
    dfd_polish_px: int = option(
        61, "prior none: where the depth is smooth (see --dfd-smooth-px), re-estimate it from the frames' cost summed "
        "over this window (a local plane moved to fit them best), odd; 1 turns it off",
        unit="px", minimum=1, maximum=241, odd=True,
    )  # fmt: skip
    dfd_coarse_to_fine: str = option(
        "auto", "prior none: sweep each tile of the frame only over the depths a half-resolution pass finds in it "
        "(each pixel's within 1.5 px of CoC); off: every depth at every pixel (exact, slower); auto: on frames of "
        "1.2 MP or more with one side of the focus", choices=AUTO_ON_OFF,
    )  # fmt: skip
    dfd_refine: bool = option(
        False, "prior none: refine the cost volume's depth through the scatter model (iterations steps)"
    )
    init: str = option(
        "dfd", "marigold-lcm: start a, b from a fit to the cost volume's depth (dfd) or at 0 (paper)", choices=INITS
    )
    self_calibrate: str = option(
        "on", "measure each blurred frame's gain per channel, vignetting and position (shift, roll, scale) against "
        "the AIF and undo them before the solve; off: trust the metadata's exposure and a still camera",
        choices=ON_OFF,
    )  # fmt: skip
    diffraction: str = option(
        "auto", "each frame's PSF includes its aperture's diffraction (the Airy pattern per colour channel at the "
        "real stop); auto: as the scene says (real frames have it, the ideal simulated body's none)",
        choices=AUTO_ON_OFF,
    )  # fmt: skip

    def __post_init__(self) -> None:
        for f in fields(self):
            f.metadata["spec"].check(f.name, getattr(self, f.name))
        if self.s_min >= self.s_max:
            raise InputError(f"SolveOptions.s_min must be < s_max, got s_min={self.s_min} ≥ s_max={self.s_max}")
        if self.dfd_near_m is not None and self.dfd_far_m is not None and self.dfd_near_m >= self.dfd_far_m:
            raise InputError(f"SolveOptions.dfd_near_m must be < dfd_far_m, got {self.dfd_near_m} ≥ {self.dfd_far_m}")

    @staticmethod
    def spec(name: str) -> Spec:
        return next(f.metadata["spec"] for f in fields(SolveOptions) if f.name == name)


@dataclass(frozen=True)
class SolveRequest:
    """What to solve a scene with: solver options, prior and frame selection.

    Attributes:
        options: the solver's settings.
        prior: ``"none"`` or ``"marigold-lcm"``.
        marigold: Marigold-LCM weights (local folder or hub id), for offline solves; the service uses its own.
        processing_resolution: Marigold's long edge; None = the checkpoint's default.
        blurred: f-numbers of the blurred frames to fit, or ``"all"`` (every blurred frame of the bracket: the
            default, the best on ``bench/dfd_bench.py``; one frame alone loses to a flat plane there).
        blurred_weights: loss weight per selected blurred frame (None = equal).
        eval_range_m: valid reference depths for the metrics.
    """

    options: SolveOptions = field(default_factory=SolveOptions)
    prior: str = "none"
    marigold: str | None = None
    processing_resolution: int | None = None
    blurred: tuple[float, ...] | str = "all"
    blurred_weights: tuple[float, ...] | None = None
    eval_range_m: tuple[float, float] = EVAL_RANGE_M

    def __post_init__(self) -> None:
        if self.prior not in PRIORS:
            raise InputError(f"prior must be one of {PRIORS}, got {self.prior!r}")
        if (isinstance(self.blurred, str) and self.blurred != "all") or not self.blurred:
            raise InputError(f"blurred must be f-numbers or 'all', got {self.blurred!r}")
        if self.processing_resolution is not None and self.processing_resolution < 8:
            raise InputError(f"processing_resolution must be ≥ 8, got {self.processing_resolution}")
        lo, hi = self.eval_range_m
        if not (0 <= lo < hi):
            raise InputError(f"eval range must satisfy 0 ≤ min < max, got {lo} and {hi}")

    @property
    def iterations(self) -> int:
        """The optimiser iterations this request runs at most (:func:`planned_iterations`)."""
        return planned_iterations(self.options, self.prior == "none")

    def frames_of(self, info: SceneInfo) -> tuple[list[FrameInfo], list[float]]:
        """The blurred frames of ``info`` this request fits, and their loss weights. ValueError names what
        the scene lacks — checked by the client before it uploads, and by the server before it solves."""
        frames = select_blurred(info, self.blurred)
        weights = self.blurred_weights
        if weights is not None and len(weights) != len(frames):
            raise InputError(f"blurred_weights has {len(weights)} weights for {len(frames)} blurred frames")
        return frames, list(weights) if weights is not None else [1.0] * len(frames)


COST_VOLUME_STAGE = "cost volume"
"""The stage of a solve that scores inverse-depth hypotheses (its steps: hypotheses)."""
ITERATIONS_STAGE = "iterations"
"""The stage of a solve that runs the optimiser (its steps: iterations, of the refinement or of Marigold's)."""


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


def planned_iterations(options: SolveOptions, weight_free: bool) -> int:
    """The optimiser iterations a solve runs at most: none for the weight-free depth unless ``dfd_refine``
    (its cost volume is the answer), else ``options.iterations`` (fewer where the loss reaches its plateau)."""
    return 0 if weight_free and not options.dfd_refine else options.iterations


def select_blurred(info: SceneInfo, f_numbers: Sequence[float] | str) -> list[FrameInfo]:
    """The blurred frames to fit: ``"all"``, or those at the given f-numbers."""
    blurred = list(info.blurred)
    if not blurred:
        raise InputError("the scene has no blurred frame: it needs one besides the aif frame")
    have = ", ".join(f"f/{f.f_number:g}" for f in blurred)
    if f_numbers == "all":
        return blurred
    chosen = []
    for n in f_numbers:
        match = [f for f in blurred if math.isclose(f.f_number, float(n), rel_tol=1e-6)]
        if not match:
            raise InputError(f"blurred: the scene has no blurred frame at f/{float(n):g}; it has {have}")
        chosen.append(match[0])
    return chosen
