import warnings

import numpy as np
import pytest
import torch

from defocus_common.lens import PAPER_LENS
from depth_server.optics import CoCClampedWarning, coc_diameter_px, gather, plan_window, render_defocus
from depth_server.optics.psf import DiscPSF, GaussianPSF
from tests.conftest import depth_for_coc
from tests.support import reference


def _scene(b, c, h, w, max_coc, dtype=torch.float64, seed=0):
    rng = np.random.default_rng(seed)
    aif = rng.uniform(0.0, 1.0, (b, c, h, w))
    coc = rng.uniform(0.0, max_coc, (b, 1, h, w))
    side = np.where(rng.uniform(size=coc.shape) < 0.5, "near", "far")
    far_ok = coc < PAPER_LENS.coc_scale_px * 0.95
    depth = np.where((side == "far") & far_ok, depth_for_coc(np.minimum(coc, 12.0), side="far"), depth_for_coc(coc))
    return torch.tensor(aif, dtype=dtype), torch.tensor(depth, dtype=dtype)


def _reference(aif, depth, psf, max_window):
    coc = coc_diameter_px(depth.double(), PAPER_LENS).numpy()
    return reference.scatter_defocus(aif.double().numpy(), coc, psf, max_window)


@pytest.mark.parametrize("psf", ["disc", "gaussian"])
@pytest.mark.parametrize(
    ("batch", "channels", "max_coc", "max_window"), [(2, 3, 6.0, 63), (1, 1, 9.0, 63), (2, 1, 4.0, 9)]
)
def test_matches_bruteforce_scatter(psf, batch, channels, max_coc, max_window):
    aif, depth = _scene(batch, channels, 13, 17, max_coc, seed=batch + channels)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CoCClampedWarning)
        got = render_defocus(aif, depth, PAPER_LENS, psf=psf, max_window=max_window)
    np.testing.assert_allclose(got.numpy(), _reference(aif, depth, psf, max_window), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("psf", ["disc", "gaussian"])
@pytest.mark.parametrize("band_rows", [1, 2, 5])
def test_the_render_by_bands_of_rows_is_the_whole_frames_bit_for_bit(monkeypatch, psf, band_rows):
    aif, depth = _scene(2, 3, 13, 17, 9.0, seed=7)  # the window reaches 5 px: past several bands
    whole = render_defocus(aif, depth, PAPER_LENS, psf=psf)
    monkeypatch.setattr(gather, "BAND_BYTES", band_rows * 2 * 3 * 17 * 8)  # rows of 2 × 3 × 17 float64 values
    banded = render_defocus(aif, depth, PAPER_LENS, psf=psf)
    assert torch.equal(banded, whole)
    np.testing.assert_allclose(banded.numpy(), _reference(aif, depth, psf, 63), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("psf", ["disc", "gaussian"])
def test_float32_matches_bruteforce(psf):
    aif, depth = _scene(2, 3, 12, 15, 7.0, dtype=torch.float32, seed=3)
    got = render_defocus(aif, depth, PAPER_LENS, psf=psf)
    assert got.dtype == torch.float32
    np.testing.assert_allclose(got.numpy(), _reference(aif, depth, psf, 63), rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("psf", ["disc", "gaussian"])
@pytest.mark.parametrize("max_window", [3, 5, 11])
def test_clamped_coc_is_reported_and_matches_clamped_reference(psf, max_window):
    aif, depth = _scene(1, 2, 11, 12, 16.0, seed=7)
    with pytest.warns(CoCClampedWarning, match=f"max_window={max_window}") as record:
        got = render_defocus(aif, depth, PAPER_LENS, psf=psf, max_window=max_window)
    assert len(record) == 1
    assert record[0].message.max_coc_px > reference.coc_cap(psf, max_window)
    np.testing.assert_allclose(got.numpy(), _reference(aif, depth, psf, max_window), rtol=1e-10, atol=1e-12)


def test_no_warning_when_the_window_holds_every_coc():
    aif, depth = _scene(1, 3, 10, 10, 8.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        render_defocus(aif, depth, PAPER_LENS, max_window=9)


def test_impulse_response_is_the_normalised_disc():
    h = w = 61
    centre = 30
    for coc in (0.0, 0.7, 1.0, 2.3, 7.0, 12.5, 20.0):
        aif = torch.zeros(1, 1, h, w, dtype=torch.float64)
        aif[0, 0, centre, centre] = 3.0
        depth = torch.full((1, 1, h, w), float(depth_for_coc(np.array(coc))), dtype=torch.float64)
        got = render_defocus(aif, depth, PAPER_LENS)[0, 0].numpy()
        kernel = reference.psf_kernel("disc", coc)
        reach = kernel.shape[0] // 2
        want = np.zeros((h, w))
        want[centre - reach : centre + reach + 1, centre - reach : centre + reach + 1] = 3.0 * kernel
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-14)


@pytest.mark.parametrize("psf", ["disc", "gaussian"])
def test_flux_is_conserved_away_from_borders(psf):
    aif, depth = _scene(2, 3, 40, 44, 12.0, seed=11)
    margin = 8  # ≥ the support radius of the largest CoC
    aif[..., :margin, :] = 0
    aif[..., -margin:, :] = 0
    aif[..., :, :margin] = 0
    aif[..., :, -margin:] = 0
    got = render_defocus(aif, depth, PAPER_LENS, psf=psf)
    torch.testing.assert_close(got.sum(dim=(2, 3)), aif.sum(dim=(2, 3)), rtol=1e-12, atol=0)


def test_border_is_zero_flux():
    # A uniform image at uniform blur loses exactly the PSF mass that falls outside the frame.
    h, w, coc = 21, 23, 6.0
    aif = torch.ones(1, 1, h, w, dtype=torch.float64)
    depth = torch.full((1, 1, h, w), float(depth_for_coc(np.array(coc))), dtype=torch.float64)
    got = render_defocus(aif, depth, PAPER_LENS)[0, 0]
    kernel = reference.psf_kernel("disc", coc)
    reach = kernel.shape[0] // 2
    corner = kernel[reach:, reach:].sum()  # the part of the PSF that lands right of and below a pixel
    assert float(got[0, 0]) == pytest.approx(corner, rel=1e-12)
    assert float(got[h // 2, w // 2]) == pytest.approx(1.0, rel=1e-12)


def test_in_focus_depth_leaves_image_unchanged():
    aif, _ = _scene(2, 3, 16, 16, 1.0)
    for depth_value in (0.8, 0.79, 0.815):  # CoC 0, 0.16, 0.24 px
        depth = torch.full((2, 1, 16, 16), depth_value, dtype=torch.float64)
        for psf in ("disc", "gaussian"):
            torch.testing.assert_close(render_defocus(aif, depth, PAPER_LENS, psf=psf), aif, rtol=1e-15, atol=0)


def test_window_is_only_as_large_as_the_largest_coc_needs():
    disc = DiscPSF()
    assert plan_window(0.0, disc, 63).window_px == 1
    assert plan_window(1.0, disc, 63).window_px == 1
    assert plan_window(1.2, disc, 63).window_px == 3
    assert plan_window(5.0, disc, 63).window_px == 5
    assert plan_window(5.01, disc, 63).window_px == 7
    plan = plan_window(100.0, disc, 63)
    assert (plan.window_px, plan.coc_cap_px, plan.clamped) == (63, 63.0, True)
    assert plan_window(63.0, disc, 63).clamped is False
    gaussian = GaussianPSF()
    assert plan_window(0.5, gaussian, 63).window_px == 1
    assert plan_window(8.0, gaussian, 63).window_px == 13  # 3σ = 6.02 px


@pytest.mark.parametrize("psf", ["disc", "gaussian"])
def test_gradcheck_image_and_depth_float64(psf):
    aif, depth = _scene(2, 2, 6, 7, 5.0, seed=5)
    aif.requires_grad_(True)
    depth.requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda x, d: render_defocus(x, d, PAPER_LENS, psf=psf, max_window=63), (aif, depth), eps=1e-6, atol=1e-7
    )


def test_gradcheck_through_clamp_and_single_input():
    aif, depth = _scene(1, 1, 6, 6, 9.0, seed=9)
    depth.requires_grad_(True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CoCClampedWarning)
        assert torch.autograd.gradcheck(lambda d: render_defocus(aif, d, PAPER_LENS, max_window=7), (depth,))
    aif.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: render_defocus(x, depth.detach(), PAPER_LENS), (aif,))


@pytest.mark.parametrize(
    ("aif_shape", "depth_shape", "message"),
    [
        ((3, 8, 8), (1, 8, 8), r"aif must have shape \[B, C, H, W\] \(4 dims\), got \(3, 8, 8\)"),
        ((1, 3, 8, 8), (1, 8, 8), r"depth_m must have shape \[B, C, H, W\] \(4 dims\)"),
        ((1, 3, 8, 8), (1, 3, 8, 8), r"depth_m must have shape \[B, 1, H, W\] = \(1, 1, 8, 8\)"),
        ((2, 3, 8, 8), (1, 1, 8, 8), r"= \(2, 1, 8, 8\) to match aif, got \(1, 1, 8, 8\)"),
        ((1, 3, 8, 8), (1, 1, 8, 9), r"got \(1, 1, 8, 9\)"),
        ((1, 3, 0, 8), (1, 1, 0, 8), "aif must not be empty"),
    ],
)
def test_rejects_bad_shapes(aif_shape, depth_shape, message):
    with pytest.raises(ValueError, match=message):
        render_defocus(torch.rand(aif_shape), torch.ones(depth_shape), PAPER_LENS)


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_rejects_bad_depth_values(bad):
    depth = torch.ones(1, 1, 5, 5)
    depth[0, 0, 2, 3] = bad
    with pytest.raises(
        ValueError,
        match=r"depth_m must be finite and > 0 m everywhere; 1 of 25 pixels are not, first at \[0, 0, 2, 3\]",
    ):
        render_defocus(torch.rand(1, 3, 5, 5), depth, PAPER_LENS)


def test_rejects_other_bad_arguments():
    aif, depth = torch.rand(1, 3, 5, 5), torch.ones(1, 1, 5, 5)
    for window in (0, 4, 62, 2.0, True):
        with pytest.raises(ValueError, match=f"max_window must be an odd integer ≥ 1, got {window!r}"):
            render_defocus(aif, depth, PAPER_LENS, max_window=window)
    with pytest.raises(ValueError, match="backend must be one of"):
        render_defocus(aif, depth, PAPER_LENS, backend="cuda")
    with pytest.raises(ValueError, match="psf must be one of"):
        render_defocus(aif, depth, PAPER_LENS, psf="box")
    with pytest.raises(ValueError, match="aif and depth_m must share dtype and device"):
        render_defocus(aif, depth.double(), PAPER_LENS)
    with pytest.raises(TypeError, match="aif must be a floating-point tensor, got torch.int64"):
        render_defocus(torch.ones(1, 3, 5, 5, dtype=torch.int64), depth, PAPER_LENS)
    with pytest.raises(TypeError, match="aif must be a torch.Tensor, got ndarray"):
        render_defocus(aif.numpy(), depth, PAPER_LENS)
    with pytest.raises(TypeError, match="lens must be a ThinLens, got dict"):
        render_defocus(aif, depth, {"f_number": 8})
    bad = aif.clone()
    bad[0, 1, 1, 1] = float("nan")
    with pytest.raises(ValueError, match="aif must hold only finite values"):
        render_defocus(bad, depth, PAPER_LENS)


@pytest.mark.parametrize("backend", ["torch", "triton"])
def test_non_contiguous_inputs_give_the_contiguous_result(backend):
    """Views that are not laid out densely — a channels-last copy, a strided crop, a transposed image —
    blur exactly as their dense copies do, on both backends, and so do their gradients."""
    device = "cuda" if backend == "triton" and torch.cuda.is_available() else "cpu"  # else interpreted on the CPU
    aif, depth = (t.to(device) for t in _scene(1, 3, 15, 19, 5.0, dtype=torch.float64, seed=7))
    wide_aif = torch.zeros(1, 3, 19, 15 * 2, dtype=torch.float64, device=device)
    wide_aif[..., ::2] = aif.transpose(-1, -2)  # stored transposed, every other column
    strided = wide_aif[..., ::2].transpose(-1, -2)
    channels_last = aif.contiguous(memory_format=torch.channels_last)
    want = render_defocus(aif, depth, PAPER_LENS, backend=backend)
    for view in (strided, channels_last):
        assert not view.is_contiguous()
        got = render_defocus(view, depth, PAPER_LENS, backend=backend)
        np.testing.assert_allclose(got.cpu().numpy(), want.cpu().numpy(), rtol=1e-12, atol=1e-14)
    crop_depth = torch.cat([depth, depth], dim=-1)[..., : depth.shape[-1]]
    assert not crop_depth.is_contiguous()
    a1, d1 = aif.clone().requires_grad_(True), depth.clone().requires_grad_(True)
    a2, d2 = strided.detach().requires_grad_(True), crop_depth.detach().requires_grad_(True)  # strided leaves
    assert not (a2.is_contiguous() or d2.is_contiguous())
    render_defocus(a1, d1, PAPER_LENS, backend=backend).square().sum().backward()
    render_defocus(a2, d2, PAPER_LENS, backend=backend).square().sum().backward()
    torch.testing.assert_close(a2.grad, a1.grad)
    torch.testing.assert_close(d2.grad, d1.grad)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_precision_on_the_torch_path_keeps_its_dtype_and_accuracy(dtype):
    aif, depth = _scene(1, 3, 12, 16, 5.0, dtype=torch.float64, seed=9)
    low_aif, low_depth = aif.to(dtype), depth.to(dtype)
    reference_out = render_defocus(low_aif.double(), low_depth.double(), PAPER_LENS, backend="torch")  # same inputs
    out = render_defocus(low_aif, low_depth, PAPER_LENS, backend="torch")
    assert out.dtype == dtype
    tolerance = 4e-3 if dtype == torch.bfloat16 else 1e-3  # the output's own rounding
    assert float((out.double() - reference_out).norm() / reference_out.norm()) < tolerance


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU (bench/gpu_check.sh runs it on one)")
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_on_the_gpu_auto_equals_the_cpu_path_with_gradients(dtype):
    """On a CUDA device ``auto`` takes the compiled Triton kernels: forward and gradients as on the CPU."""
    aif, depth = _scene(1, 3, 33, 47, 9.0, dtype=dtype, seed=11)
    outs = []
    for device in ("cpu", "cuda"):
        a, d = aif.to(device).requires_grad_(True), depth.to(device).requires_grad_(True)
        out = render_defocus(a, d, PAPER_LENS)
        out.square().sum().backward()
        outs.append([t.detach().cpu() for t in (out, a.grad, d.grad)])
    tolerance = dict(rtol=1e-5, atol=1e-6) if dtype == torch.float32 else dict(rtol=1e-10, atol=1e-12)
    for cpu, gpu in zip(*outs, strict=True):
        torch.testing.assert_close(gpu, cpu, **tolerance)
