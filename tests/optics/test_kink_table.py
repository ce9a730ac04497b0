"""The kink table's weight sums and noise against each kernel built and summed out by brute force (numpy loops over
its offsets), without and with diffraction, and the scorer's noise weights from it against the formula on kernels."""

import math

import numpy as np
import pytest
import torch

from defocus_common.lens import ThinLens
from depth_server.optics import DiscPSF, GaussianPSF
from depth_server.optics.diffraction import Diffraction, psf_energy
from depth_server.optics.kink_table import MAX_REACH_PX, kink_table, noise_products
from depth_server.optics.psf import psf_kernels
from depth_server.solver.hypotheses import coc_at_inverse
from depth_server.solver.scorer import Scorer

PITCH_M = 32e-6


def _brute_weights(coc: float, reach: int) -> np.ndarray:
    """The disc's unnormalised weights clamp((c + 1)/2 − m, 0, 1) on the (2·reach + 1)² grid, a loop an offset."""
    out = np.zeros((2 * reach + 1, 2 * reach + 1))
    for i in range(-reach, reach + 1):
        for j in range(-reach, reach + 1):
            out[i + reach, j + reach] = min(max((coc + 1.0) / 2.0 - math.hypot(i, j), 0.0), 1.0)
    return out


@pytest.mark.parametrize("reach", [3, 9])
def test_sums_and_noise_match_each_kernel_summed_by_brute_force(reach):
    rng = np.random.default_rng(reach)
    # CoCs between kinks, on kinks, and the widest whose support fits the grid
    cocs = np.concatenate([rng.uniform(0.0, 2 * reach - 1, 40), [0.0, 1.0, 3.0, 2 * reach - 1.0]])
    total, power = kink_table("disc", reach, None, 0.0).at(cocs)
    for c, s, e in zip(cocs, total, power, strict=True):
        weights = _brute_weights(float(c), reach)
        assert s == pytest.approx(weights.sum(), rel=1e-12)
        assert e == pytest.approx((weights**2).sum(), rel=1e-12)


def test_with_diffraction_the_noise_is_that_of_each_kernel_convolved_with_the_airy_pattern():
    diffraction = Diffraction(PITCH_M, 22.0)
    reach = 7
    cocs = torch.linspace(0.0, 12.9, 57, dtype=torch.float64) + 0.013
    for f_number in (4.0, 22.0):
        total, power = kink_table("disc", reach, diffraction, f_number).at(cocs.numpy())
        kernels, sums = psf_kernels(DiscPSF(), cocs, reach)
        expected = psf_energy(kernels, diffraction, f_number) * sums**2
        np.testing.assert_allclose(total, sums.numpy(), rtol=1e-12)
        np.testing.assert_allclose(power, expected.numpy(), rtol=1e-10)


def test_noise_products_cross_term_is_the_inner_product():
    rng = np.random.default_rng(3)
    weights = torch.from_numpy(rng.uniform(0.0, 1.0, (5, 7, 7)))
    energy, cross = noise_products(weights, None, 0.0)
    np.testing.assert_allclose(energy.numpy(), (weights**2).sum(dim=(-2, -1)).numpy(), rtol=1e-12)
    np.testing.assert_allclose(cross.numpy(), (weights[:-1] * weights[1:]).sum(dim=(-2, -1)).numpy(), rtol=1e-12)


def test_what_a_table_cannot_hold_is_refused():
    assert DiscPSF().linear_between_kinks and not GaussianPSF().linear_between_kinks
    with pytest.raises(ValueError, match="linear between its kinks"):
        kink_table("gaussian", 5, None, 0.0)
    for reach in (0, MAX_REACH_PX + 1):
        with pytest.raises(ValueError, match="reach must be within"):
            kink_table("disc", reach, None, 0.0)
    table = kink_table("disc", 4, None, 0.0)
    assert table.covers(np.array([0.0, 7.0])) and not table.covers(np.array([7.01]))
    with pytest.raises(ValueError, match="beyond the table"):
        table.at(np.array([2.0, 7.5]))


@pytest.mark.parametrize("psf", [DiscPSF(), GaussianPSF()])
@pytest.mark.parametrize("diffraction", [None, Diffraction(PITCH_M, 22.0)], ids=["plain", "diffraction"])
def test_scorer_noise_weights_are_share_over_the_kernels_noise(psf, diffraction):
    def lens(f_number: float) -> ThinLens:
        return ThinLens(0.05, 2.4, f_number, PITCH_M)

    image = torch.zeros(1, 3, 24, 24, dtype=torch.float64)
    lenses, weights, aif_lens = [lens(8.0), lens(4.0)], [1.0, 3.0], lens(22.0)
    # within the table, CoCs past its 17 px (f/4: 41 px at 2.5 /m), a grid wider than any tabulated
    for reach, inverse in ((9, torch.linspace(0.2, 0.6, 23, dtype=torch.float64)),
                           (9, torch.linspace(0.2, 2.5, 23, dtype=torch.float64)),
                           (MAX_REACH_PX + 1, torch.linspace(0.2, 0.6, 5, dtype=torch.float64))):  # fmt: skip
        _check_noise_weights(psf, diffraction, lenses, weights, aif_lens, reach, inverse, image)


def _check_noise_weights(psf, diffraction, lenses, weights, aif_lens, reach, inverse, image):
    scorer = Scorer([image], [image, image], lenses, weights, aif_lens, psf, reach, diffraction)
    got = scorer.noise_weights(inverse)

    def noise(lens: ThinLens, f_number: float) -> tuple[torch.Tensor, torch.Tensor]:
        kernels, sums = psf_kernels(psf, coc_at_inverse(lens, inverse), reach)
        return sums, psf_energy(kernels, diffraction, f_number if diffraction is not None else 0.0)

    s_aif, e_aif = noise(aif_lens, 22.0)
    for row, lens_b, share in zip(got, lenses, (0.25, 0.75), strict=True):
        s_b, e_b = noise(lens_b, lens_b.f_number)
        np.testing.assert_allclose(row.numpy(), (share / ((s_b * s_aif) ** 2 * (e_b + e_aif))).numpy(), rtol=1e-10)
