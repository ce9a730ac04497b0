import math

import numpy as np
import pytest
import torch

from depth_server.optics import DiscPSF, GaussianPSF, get_psf
from tests.support import reference

CASES = [(DiscPSF(), reference.disc_weight), (GaussianPSF(), reference.gaussian_weight)]


@pytest.mark.parametrize(("psf", "ref"), CASES, ids=["disc", "gaussian"])
def test_weight_matches_piecewise_reference(psf, ref):
    coc = torch.tensor(np.linspace(0.0, 30.0, 61), dtype=torch.float64)
    for m in np.linspace(0.0, 17.0, 69):
        got = psf.weight(float(m), coc).numpy()
        np.testing.assert_allclose(got, [ref(float(m), float(c)) for c in coc], rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize(("psf", "ref"), CASES, ids=["disc", "gaussian"])
def test_weight_derivative_matches_finite_difference(psf, ref):
    rng = np.random.default_rng(1)
    eps = 1e-6
    for _ in range(200):
        c, m = rng.uniform(0.0, 25.0), rng.uniform(0.0, 14.0)
        numeric = (ref(m, c + eps) - ref(m, c - eps)) / (2 * eps)
        if abs(ref(m, c + eps) - ref(m, c - eps)) > 1e-3:  # stepped over a jump of the truncated Gaussian
            continue
        got = float(psf.weight_dcoc(m, torch.tensor(c, dtype=torch.float64)))
        assert got == pytest.approx(numeric, abs=1e-6)


@pytest.mark.parametrize("psf", [DiscPSF(), GaussianPSF()], ids=["disc", "gaussian"])
def test_support_bounds_the_weight_and_inverts(psf):
    for c in np.linspace(0.0, 40.0, 81):
        radius = psf.support_px(float(c))
        beyond = torch.tensor(np.linspace(radius, radius + 5.0, 11))
        for m in beyond:
            assert float(psf.weight(float(m), torch.tensor(float(c), dtype=torch.float64))) == 0.0
        assert float(psf.weight(0.0, torch.tensor(float(c), dtype=torch.float64))) > 0.0
        if psf.coc_at_support_px(radius) > 0:
            assert psf.coc_at_support_px(radius) == pytest.approx(c, abs=1e-9)


def test_in_focus_psfs_are_a_single_pixel():
    # Disc: below one pixel. Gaussian: while 3σ < 1 px, i.e. c < 4·sqrt(1/9 − σ₀²) ≈ 0.88 px.
    for psf, largest in ((DiscPSF(), 0.999), (GaussianPSF(), 0.88)):
        coc = torch.tensor([0.0, 0.5, largest], dtype=torch.float64)
        assert torch.all(psf.weight(1.0, coc) == 0)
        assert torch.all(psf.weight(0.0, coc) > 0)
        assert psf.coc_at_support_px(1.0) >= largest


def test_disc_second_moment_matches_gaussian_sigma():
    # The Gaussian ablation is tied to the CoC by the disc's per-axis second moment, c²/16.
    c = 24.0
    kernel = reference.psf_kernel("disc", c)
    reach = kernel.shape[0] // 2
    ys = np.arange(-reach, reach + 1)[:, None]
    assert (kernel * ys**2).sum() == pytest.approx((c / 4) ** 2, rel=0.02)


def test_the_options_offer_every_psf_and_only_those():
    from defocus_common.solve_options import PSF_NAMES
    from depth_server.optics.psf import PSFS

    assert tuple(PSFS) == PSF_NAMES


def test_get_psf_by_name_and_unknown():
    assert get_psf("disc").name == "disc" and get_psf("gaussian").name == "gaussian"
    psf = GaussianPSF(sigma_floor_px=0.3)
    assert get_psf(psf) is psf
    with pytest.raises(ValueError, match=r"psf must be one of \['disc', 'gaussian'\], got 'box'"):
        get_psf("box")
    assert math.isfinite(GaussianPSF().support_px(0.0))


@pytest.mark.parametrize("psf", [DiscPSF(), GaussianPSF()], ids=["disc", "gaussian"])
def test_kinks_are_exactly_where_a_weight_on_the_pixel_grid_stops_being_smooth_in_the_coc(psf):
    """Between two kinks every weight W(m; c) of the grid's distances is smooth in c (affine for the disc); at a
    kink some weight bends (the disc) or jumps (the truncated Gaussian)."""
    top = 9.0
    kinks = psf.kinks_px(top)
    assert kinks == sorted(kinks) and all(0 < c <= top for c in kinks) and len(set(kinks)) == len(kinks)
    distances = torch.tensor([math.hypot(i, j) for i in range(8) for j in range(i, 8)], dtype=torch.float64)
    coc = torch.linspace(0.01, top, 20000, dtype=torch.float64)
    weight = torch.stack([psf.weight(float(m), coc) for m in distances])  # [distances, samples]
    step = float(coc[1] - coc[0])
    if isinstance(psf, DiscPSF):
        rough = (weight[:, 2:] - 2 * weight[:, 1:-1] + weight[:, :-2]).abs().amax(0) > 1e-9  # a slope changes
        where = coc[1:-1][rough]
    else:
        rough = (weight[:, 1:] - weight[:, :-1]).abs().amax(0) > 0.005  # a weight jumps in
        where = coc[1:][rough]
    near = lambda c: min(abs(c - k) for k in kinks) <= 1.5 * step  # noqa: E731
    assert all(near(float(c)) for c in where)  # nothing bends away from a kink
    assert all(
        any(abs(float(c) - k) <= 1.5 * step for c in where) for k in kinks if 0.05 < k < top - 0.01
    )  # each one bends
