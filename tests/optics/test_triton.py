"""The Triton kernels against the PyTorch path and the brute-force reference: compiled on a GPU when the run has
one, else on the CPU under TRITON_INTERPRET=1 (conftest chooses)."""

import warnings

import numpy as np
import pytest
import torch

pytest.importorskip("triton")

from defocus_common.lens import PAPER_LENS
from depth_server.optics import CoCClampedWarning, coc_diameter_px, plan_window, render_defocus
from depth_server.optics import triton_defocus as td
from depth_server.optics.psf import DiscPSF, GaussianPSF, get_psf
from tests.conftest import depth_for_coc
from tests.support import reference

DEVICE = "cpu" if td.INTERPRETED else "cuda"
pytestmark = pytest.mark.skipif(
    not (td.INTERPRETED or torch.cuda.is_available()), reason="needs a GPU or TRITON_INTERPRET=1 before import"
)


def _inputs(b, c, h, w, max_coc, dtype=torch.float32, seed=0):
    rng = np.random.default_rng(seed)
    coc = rng.uniform(0.0, max_coc, (b, 1, h, w))
    depth = torch.tensor(depth_for_coc(coc), dtype=dtype, device=DEVICE)
    return torch.tensor(rng.uniform(0, 1, (b, c, h, w)), dtype=dtype, device=DEVICE), depth


def _both(image, depth, psf, max_window, tile):
    """(PyTorch path, Triton) forward outputs and (image, depth) gradients for one upstream gradient."""
    kernel = get_psf(psf)
    coc = coc_diameter_px(depth.double(), PAPER_LENS)
    plan = plan_window(float(coc.max()), kernel, max_window)
    grad = torch.rand(image.shape, generator=torch.Generator().manual_seed(1)).to(image.device, image.dtype)
    results = []
    for run in ("torch", "triton"):
        x, d = image.clone().requires_grad_(True), depth.clone().requires_grad_(True)
        if run == "torch":
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", CoCClampedWarning)
                out = render_defocus(x, d, PAPER_LENS, psf=psf, max_window=max_window, backend="torch")
        else:
            out = td.defocus_triton(x, d, PAPER_LENS, plan.coc_cap_px, kernel, plan.half_px, tile)
        out.backward(grad)
        results.append((out.detach(), x.grad, d.grad))
    return results


@pytest.mark.parametrize("psf", ["disc", "gaussian"])
@pytest.mark.parametrize(
    ("batch", "channels", "size", "max_coc", "max_window", "tile"),
    [
        (1, 3, (9, 13), 6.0, 63, (4, 8)),  # tiles cut the frame unevenly, borders on every side
        (2, 1, (7, 11), 4.0, 5, (4, 8)),  # CoCs clamped to a small window
        (1, 5, (5, 9), 3.0, 63, (2, 4)),  # channels padded to the next power of two
    ],
)
def test_forward_and_gradients_equal_the_pytorch_path(psf, batch, channels, size, max_coc, max_window, tile):
    image, depth = _inputs(batch, channels, *size, max_coc, seed=batch * 10 + channels)
    (ref, ref_gx, ref_gd), (out, gx, gd) = _both(image, depth, psf, max_window, tile)
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(gx, ref_gx, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(gd, ref_gd, rtol=2e-4, atol=1e-5 * float(ref_gd.abs().max()))


def test_matches_bruteforce_scatter_and_render_defocus_dispatch():
    image, depth = _inputs(1, 3, 8, 12, 5.0, dtype=torch.float64, seed=4)
    got = render_defocus(image, depth, PAPER_LENS, backend="triton")
    want = reference.scatter_defocus(image.cpu().numpy(), coc_diameter_px(depth, PAPER_LENS).cpu().numpy(), "disc", 63)
    np.testing.assert_allclose(got.cpu().numpy(), want, rtol=1e-6, atol=1e-9)
    # auto takes Triton for CUDA tensors and keeps CPU tensors on the PyTorch path, even under the interpreter
    auto = render_defocus(image, depth, PAPER_LENS)
    tolerance = dict(rtol=1e-6, atol=1e-9) if image.is_cuda else dict(rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(auto.cpu(), torch.from_numpy(want), **tolerance)


def test_tiles_loop_over_different_radii():
    # Left half in focus, right half blurred: tiles need different windows, and the result is unchanged.
    h, w = 8, 32
    coc = np.zeros((1, 1, h, w))
    coc[..., 20:] = 7.0
    depth = torch.tensor(depth_for_coc(coc), dtype=torch.float32, device=DEVICE)
    image = torch.rand(1, 3, h, w, device=DEVICE)
    own, reach = td.tile_radii(coc_diameter_px(depth, PAPER_LENS), DiscPSF(), half_px=31, tile=(4, 8))
    assert own.tolist() == [[0, 0, 3, 3, 0, 0, 3, 3]]
    assert reach.tolist() == [[3, 3, 3, 3, 3, 3, 3, 3]]
    own_far, reach_far = td.tile_radii(coc_diameter_px(depth, PAPER_LENS), DiscPSF(), half_px=3, tile=(4, 4))
    assert own_far[0, :4].tolist() == [0, 0, 0, 0] and reach_far[0, :8].tolist() == [0, 0, 0, 0, 3, 3, 3, 3]
    (ref, ref_gx, ref_gd), (out, gx, gd) = _both(image, depth, "disc", 63, (4, 8))
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(gx, ref_gx, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(gd, ref_gd, rtol=2e-4, atol=1e-6)


@pytest.mark.parametrize("psf", [DiscPSF(), GaussianPSF()], ids=["disc", "gaussian"])
def test_gradcheck_float64(psf):
    image, depth = _inputs(1, 2, 5, 6, 4.0, dtype=torch.float64, seed=8)
    image.requires_grad_(True)
    depth.requires_grad_(True)
    plan = plan_window(float(coc_diameter_px(depth.detach(), PAPER_LENS).max()), psf, 63)

    def op(x, d):
        return td.defocus_triton(x, d, PAPER_LENS, plan.coc_cap_px, psf, plan.half_px, (4, 4))

    assert torch.autograd.gradcheck(op, (image, depth), eps=1e-6, atol=1e-6, fast_mode=True)


def test_half_precision_inputs_accumulate_in_float32():
    image, depth = _inputs(1, 3, 6, 10, 4.0, seed=3)
    image, depth = image.bfloat16(), depth.bfloat16()
    ref = render_defocus(image.double(), depth.double(), PAPER_LENS, backend="torch")  # same rounded inputs
    out = render_defocus(image, depth, PAPER_LENS, backend="triton")
    assert out.dtype == torch.bfloat16
    assert float((out.double() - ref).norm() / ref.norm()) < 4e-3  # bf16 output rounding, no more


def test_backend_triton_refuses_clearly(monkeypatch):
    image, depth = _inputs(1, 3, 4, 4, 2.0)
    image, depth = image.cpu(), depth.cpu()  # the interpreter's refusal is about CPU tensors

    class Box:
        name = "box"

        def weight(self, dist_px, coc_px):
            return (dist_px <= coc_px / 2).to(coc_px.dtype)

        def weight_dcoc(self, dist_px, coc_px):
            return torch.zeros_like(coc_px)

        def support_px(self, coc_px):
            return coc_px / 2 + 1

        def coc_at_support_px(self, radius_px):
            return 2 * radius_px - 2

    with pytest.raises(ValueError, match="implement the disc and Gaussian PSFs, not Box"):
        render_defocus(image, depth, PAPER_LENS, psf=Box(), backend="triton")
    monkeypatch.setattr(td, "INTERPRETED", False)
    with pytest.raises(ValueError, match="needs TRITON_INTERPRET=1 set before depth_server is imported"):
        render_defocus(image, depth, PAPER_LENS, backend="triton")
    monkeypatch.setattr(td, "TRITON_AVAILABLE", False)
    with pytest.raises(ValueError, match="triton is not installed"):
        render_defocus(image, depth, PAPER_LENS, backend="triton")


def test_depth_server_works_without_triton_installed():
    import subprocess
    import sys

    code = (
        "import sys; sys.modules['triton'] = None\n"
        "import torch\n"
        "from defocus_common.lens import PAPER_LENS\n"
        "from depth_server.optics import render_defocus, triton_defocus\n"
        "assert not triton_defocus.TRITON_AVAILABLE\n"
        "out = render_defocus(torch.rand(1, 3, 8, 8), torch.full((1, 1, 8, 8), 1.5), PAPER_LENS)\n"
        "try:\n"
        "    render_defocus(torch.rand(1, 3, 8, 8), torch.full((1, 1, 8, 8), 1.5), PAPER_LENS, backend='triton')\n"
        "except ValueError as error:\n"
        "    print(error)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "triton is not installed" in done.stdout


def test_kernels_compile_for_hopper_without_spills():
    # The whole compiler (Triton IR to cubin via ptxas) runs without a GPU: the compiled path is
    # checked here even though only the interpreter can execute on this machine.
    import os
    import subprocess
    import sys
    from pathlib import Path

    env = {k: v for k, v in os.environ.items() if k != "TRITON_INTERPRET"}
    script = Path(__file__).resolve().parents[2] / "bench" / "triton_compile_report.py"
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, env=env, timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr
    rows = [line for line in done.stdout.splitlines() if line.startswith(("normaliser", "forward", "backward"))]
    assert len(rows) == 24 and all(line.split()[-3:-1] == ["0", "0"] for line in rows), done.stdout
