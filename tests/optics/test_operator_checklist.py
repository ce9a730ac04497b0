"""The shared per-operator checklist (``tests/support/operator_checklist.py``) applied to every operator of the
forward model: render_defocus, the CoC, the two residuals (exact two-frame, AIF taken as sharp), the kernel energy
that normalises the exact one, the confidence map and the cost volume."""

import pytest
import torch

from tests.support.operator_checklist import OPERATORS, Operator

CPU = torch.device("cpu")
DEVICES = [CPU] + ([torch.device("cuda")] if torch.cuda.is_available() else [])
BY_NAME = {op.name: op for op in OPERATORS}
DIFFERENTIABLE = [op.name for op in OPERATORS if not op.not_differentiable]
COMPILED = [op.name for op in OPERATORS if not op.not_compiled]


def test_every_check_applies_or_says_why_not():
    assert len(BY_NAME) == len(OPERATORS) == 7
    for op in OPERATORS:
        assert op.bad, f"{op.name}: no misuse declared"
        for reason in (op.not_differentiable, op.not_compiled):
            assert reason == "" or len(reason) > 40, f"{op.name}: a check left out needs its reason"


@pytest.mark.parametrize("name", BY_NAME)
def test_smoke(name):
    op: Operator = BY_NAME[name]
    fn, inputs = op.build(torch.float64, CPU)
    out = fn(*inputs)
    assert tuple(out.shape) == op.shape and out.dtype == torch.float64 and bool(torch.isfinite(out).all())
    assert float(out.abs().max()) > 0  # not a constant zero


@pytest.mark.parametrize("name", BY_NAME)
def test_bad_input_is_refused_naming_the_field(name):
    for misuse, error, words in BY_NAME[name].bad:
        with pytest.raises(error) as caught:
            misuse()
        assert words in str(caught.value), (name, str(caught.value))


@pytest.mark.parametrize("name", DIFFERENTIABLE)
def test_float64_gradcheck(name):
    fn, inputs = BY_NAME[name].build(torch.float64, CPU)
    inputs = tuple(x.detach().requires_grad_() for x in inputs)
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6, fast_mode=True)


@pytest.mark.filterwarnings("ignore:Dynamo detected a call to a `functools.lru_cache`")  # the tables are pure
@pytest.mark.parametrize("name", COMPILED)
def test_torch_compile_gives_the_eager_values_and_gradients(name):
    op = BY_NAME[name]
    fn, inputs = op.build(torch.float64, CPU)
    torch._dynamo.reset()
    try:
        compiled = torch.compile(fn, backend="aot_eager")
        results = []
        for run in (fn, compiled):
            leaves = tuple(x.detach().clone().requires_grad_(not op.not_differentiable) for x in inputs)
            out = run(*leaves)
            grads = torch.autograd.grad(out.sum(), leaves) if not op.not_differentiable else ()
            results.append((out.detach(), grads))
    finally:
        torch._dynamo.reset()
    (eager, eager_grads), (got, got_grads) = results
    torch.testing.assert_close(got, eager, rtol=1e-10, atol=1e-12)
    for g, e in zip(got_grads, eager_grads, strict=True):
        torch.testing.assert_close(g, e, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("device", DEVICES, ids=str)
@pytest.mark.parametrize("name", BY_NAME)
def test_the_output_follows_the_inputs_dtype_and_device(name, device):
    op = BY_NAME[name]
    fn64, inputs64 = op.build(torch.float64, CPU)
    reference = fn64(*inputs64)
    for dtype in (torch.float32, torch.float64):
        fn, inputs = op.build(dtype, device)
        out = fn(*inputs)
        assert out.dtype == dtype and out.device.type == device.type and bool(torch.isfinite(out).all()), name
        if op.float32_rtol is not None:
            scale = float(reference.abs().max())
            torch.testing.assert_close(
                out.double().cpu(), reference, rtol=op.float32_rtol, atol=op.float32_rtol * scale
            )
