"""SolveOptions is declared once: every field reaches the CLI, the wire and back unchanged, and its bounds are
enforced from its declaration."""

import argparse
import dataclasses
import math

import pytest

from defocus_common.cli.solve_flags import add_solve_arguments, solve_request_from_args
from defocus_common.solve_options import SolveOptions, SolveRequest
from defocus_common.wire import request_from_proto, request_to_proto

# A value other than the default for every field: adding a field without adding it here fails the test below.
CHANGED = {
    "iterations": 37, "lr_latent": 2e-3, "lr_scale": 7e-3, "s_min": 0.9, "s_max": 6.5, "psf": "gaussian",
    "max_window": 31, "fix_latent": True, "side": "near", "early_stop_rel": 0.01, "early_stop_patience": 9,
    "border_px": 5, "seed": 11, "confidence_ref_m": 0.12, "aif_blur": "ignore", "dfd_near_m": 0.6,
    "dfd_far_m": 9.0, "dfd_aggregation": "guided", "dfd_median_px": 121, "dfd_smooth_px": 201, "dfd_polish_px": 31,
    "dfd_refine": True,
    "init": "paper", "self_calibrate": "off", "diffraction": "on", "dfd_coarse_to_fine": "off",
}  # fmt: skip


def _argv(values: dict) -> list[str]:
    argv = []
    for f in dataclasses.fields(SolveOptions):
        spec = f.metadata["spec"]
        flag = spec.flag or "--" + f.name.replace("_", "-")
        if spec.kind is bool:
            argv += [flag] if values[f.name] else []
        else:
            argv += [flag, repr(values[f.name]) if isinstance(values[f.name], float) else str(values[f.name])]
    return argv


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser()
    add_solve_arguments(parser)
    return parser


def test_every_field_walks_cli_request_proto_request_unchanged():
    assert set(CHANGED) == {f.name for f in dataclasses.fields(SolveOptions)}
    for name in CHANGED:
        assert CHANGED[name] != getattr(SolveOptions(), name), name
    request_flags = ["--prior", "marigold-lcm", "--blurred", "8,4", "--blurred-weights", "1,2", "--eval-min-m", "0.3",
                     "--processing-resolution", "512"]  # fmt: skip
    args = _parser().parse_args([*_argv(CHANGED), *request_flags])
    request = solve_request_from_args(args)
    assert request.options == SolveOptions(**CHANGED)
    back = request_from_proto(request_to_proto(request))
    assert back.options == request.options and dataclasses.replace(back, marigold=None) == dataclasses.replace(
        request, marigold=None
    )
    assert back.eval_range_m == (0.3, math.inf)


def test_defaults_walk_the_same_way_and_unset_wire_fields_take_them():
    request = solve_request_from_args(_parser().parse_args([]))
    assert request == SolveRequest()
    assert request_from_proto(request_to_proto(request)) == request
    from defocus.v1 import depth_service_pb2 as pb

    assert request_from_proto(pb.SolveOptions()) == SolveRequest()


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("iterations", 0, "SolveOptions.iterations must be an integer ≥ 1, got 0"),
        ("max_window", 4, "SolveOptions.max_window must be an odd integer ≥ 1, got 4"),
        ("early_stop_rel", 1.0, "SolveOptions.early_stop_rel must be a number in (0, 1), got 1.0"),
        ("lr_latent", math.inf, "SolveOptions.lr_latent must be a finite number > 0, got inf"),
        ("border_px", -1, "SolveOptions.border_px must be an integer ≥ 0, got -1"),
        ("border_px", 2.5, "SolveOptions.border_px must be an integer ≥ 0, got 2.5"),
        ("fix_latent", 1, "SolveOptions.fix_latent must be true or false, got 1"),
        ("psf", "box", "SolveOptions.psf must be one of ('disc', 'gaussian'), got 'box'"),
        ("seed", None, "SolveOptions.seed must be set, got None"),
        ("confidence_ref_m", 0.0, "SolveOptions.confidence_ref_m must be a finite number > 0, got 0.0"),
    ],
)
def test_bounds_come_from_the_declaration(field, value, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        SolveOptions(**{field: value})


def test_every_field_has_a_flag_with_its_help_and_unit():
    text = _parser().format_help()
    for f in dataclasses.fields(SolveOptions):
        spec = f.metadata["spec"]
        assert (spec.flag or "--" + f.name.replace("_", "-")) in text, f.name
        assert spec.help and (not spec.unit or spec.unit in text)


def test_a_job_record_written_as_the_wire_json_reads_back():
    """The job queue records a request as the wire message's JSON; records written before a field existed
    (a subset of keys) read with the defaults, and a hostile record is an InputError."""
    from defocus_common.errors import InputError
    from defocus_common.wire import request_from_json, request_to_json

    request = SolveRequest(SolveOptions(**CHANGED), prior="marigold-lcm", blurred="all", eval_range_m=(0.2, 9.0))
    assert request_from_json(request_to_json(request)) == request
    assert request_from_json({"iterations": 7, "seed": "3"}) == SolveRequest(SolveOptions(iterations=7, seed=3))
    with pytest.raises(InputError, match="options"):
        request_from_json({"iterations": "many"})
