"""The solve options as command-line flags: one per :class:`~defocus_common.solve_options.SolveOptions` field, from
its :class:`~defocus_common.solve_options.Spec`, the same on every command that solves or submits a solve."""

from __future__ import annotations

import argparse
import re
from dataclasses import fields

from defocus_common.cli.args import numbers
from defocus_common.errors import InputError
from defocus_common.solve_options import EVAL_RANGE_M, PRIORS, SolveOptions, SolveRequest, Spec


def _blurred(text: str) -> str | tuple[float, ...]:
    return "all" if text == "all" else numbers(text)


def add_solve_arguments(parser: argparse.ArgumentParser, *, marigold_path: bool = True) -> None:
    """The solve options, the same on every command that solves or submits a solve: one flag per
    :class:`SolveOptions` field (from its :class:`Spec`), then the request's own."""
    group = parser.add_argument_group("solve options (defaults: the paper's)")
    group.add_argument("--prior", choices=PRIORS, default="none", help="depth prior (none: defocus alone)")
    if marigold_path:
        group.add_argument("--marigold", metavar="PATH_OR_ID", help="Marigold-LCM weights: local folder or hub id")
    group.add_argument("--processing-resolution", type=int, help="Marigold's long edge (default: the checkpoint's)")
    group.add_argument(
        "--blurred",
        type=_blurred,
        default="all",
        help="f-numbers of the blurred frames to fit, e.g. 8, or all (default: all, every blurred frame)",
    )
    group.add_argument("--blurred-weights", type=numbers, help="loss weight per blurred frame, e.g. 1,0.5")
    for f in fields(SolveOptions):
        spec: Spec = f.metadata["spec"]
        flag = _flag(f.name)
        text = spec.help + (f"; {spec.unit}" if spec.unit else "")
        if spec.kind is bool:
            group.add_argument(flag, dest=f.name, action="store_true", help=text)
        else:
            group.add_argument(flag, dest=f.name, type=spec.kind, default=f.default, choices=spec.choices, help=text)
    lo, hi = EVAL_RANGE_M
    group.add_argument("--eval-min-m", type=float, default=lo, help="metrics: nearest valid reference depth; m")
    group.add_argument("--eval-max-m", type=float, default=hi, help="metrics: farthest valid reference depth; m")


def _flag(name: str) -> str:
    spec: Spec = SolveOptions.spec(name)
    return spec.flag or "--" + name.replace("_", "-")


def solve_request_from_args(args: argparse.Namespace) -> SolveRequest:
    """A SolveRequest from arguments declared by :func:`add_solve_arguments`; ValueError names a bad one by its
    flag."""
    try:
        options = SolveOptions(**{f.name: getattr(args, f.name) for f in fields(SolveOptions)})
    except InputError as error:
        # "SolveOptions.x" and the names with an underscore (s_min), which prose never holds, become their flags
        names = "|".join(f.name for f in fields(SolveOptions) if "_" in f.name)
        message = re.sub(r"SolveOptions\.(\w+)", lambda m: _flag(m.group(1)), str(error))
        message = re.sub(rf"(?<![\w-])({names})\b", lambda m: _flag(m.group(1)), message)
        raise InputError(message) from None
    return SolveRequest(
        options=options,
        prior=args.prior,
        marigold=getattr(args, "marigold", None),
        processing_resolution=args.processing_resolution,
        blurred=args.blurred,
        blurred_weights=None if args.blurred_weights is None else tuple(args.blurred_weights),
        eval_range_m=(args.eval_min_m, args.eval_max_m),
    )
