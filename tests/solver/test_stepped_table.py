"""The focus-stepped frame's cost from tables (the fit of the step's trials), against each pixel's own cross residual
summed out by brute force and against the scorer's :func:`costs_at`, without and with diffraction."""

from dataclasses import replace

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from defocus_common.lens import ThinLens
from depth_server.optics import DiscPSF, GaussianPSF
from depth_server.optics.diffraction import Diffraction
from depth_server.optics.psf import psf_kernels
from depth_server.solver.focus_step import stepped_lens
from depth_server.solver.folded_volume import costs_at
from depth_server.solver.frames import BlurredFrame, DefocusInputs
from depth_server.solver.hypotheses import KINK_LIMIT_PX, coc_at_inverse
from depth_server.solver.stepped_table import TABLE_STEP_PX, SteppedCosts, coc_grid
from tests.support.scenes import texture

FOCUS_M, PITCH_M = 2.3, 32e-6


def _lens(f_number: float, focus_m: float = FOCUS_M) -> ThinLens:
    return ThinLens(0.05, focus_m, f_number, PITCH_M)


@pytest.fixture(scope="module")
def window():
    """Float64 images of a texture (no model needed: the costs compare residuals, not fits), an f/22 AIF and an f/4
    frame focused 0.2 D nearer, and each pixel's two depths either side of the focus, 1.4–5 m."""
    rng = np.random.default_rng(5)
    h, w = 40, 56

    def image() -> torch.Tensor:
        return torch.from_numpy(texture(h, w) + rng.normal(0.0, 0.01, (h, w, 3))).permute(2, 0, 1)[None]

    stepped = BlurredFrame(image(), _lens(4.0), focus_step="near")
    inputs = DefocusInputs(image(), (BlurredFrame(image(), _lens(8.0)), stepped), _lens(22.0), "both", 1.2, 6.0)
    defocus = torch.from_numpy(rng.uniform(0.0, 1.0 / FOCUS_M - 1.0 / 5.0, (1, 1, h, w)))
    return inputs, torch.cat([1.0 / FOCUS_M + defocus.clamp(max=1 / 1.4 - 1 / FOCUS_M), 1.0 / FOCUS_M - defocus])


def _brute_cost(aif: torch.Tensor, image: torch.Tensor, depths: torch.Tensor, lens: ThinLens, aif_lens: ThinLens):
    """Each pixel's cost from its own two kernels: (h(c₂) ⊛ A − h(c_aif) ⊛ B)² over ‖h(c₂)‖² + ‖h(c_aif)‖², the
    channels' mean, summed at the pixel alone (zeros beyond the image's edges)."""
    reach = 8
    patches = [F.unfold(F.pad(x, (reach,) * 4), 2 * reach + 1) for x in (aif, image)]  # [1, C·K², H·W]
    c, k2 = aif.shape[1], (2 * reach + 1) ** 2
    a, b = (p.reshape(c, k2, -1) for p in patches)
    out = []
    for u in depths.reshape(len(depths), -1):
        h_step, _ = psf_kernels("disc", coc_at_inverse(lens, u), reach)  # [N, K, K]
        h_aif, _ = psf_kernels("disc", coc_at_inverse(aif_lens, u), reach)
        r = torch.einsum("ckn,nk->cn", a, h_step.flatten(1)) - torch.einsum("ckn,nk->cn", b, h_aif.flatten(1))
        energy = h_step.square().sum((-2, -1)) + h_aif.square().sum((-2, -1))
        out.append((r.square().mean(dim=0) / energy).reshape(depths.shape[-2:]))
    return torch.stack(out)[:, None]


def test_the_tables_give_each_pixels_own_cross_residual_at_any_step(window):
    """Within the kinks the table follows (every CoC here ≤ KINK_LIMIT_PX) the disc's weights are linear in c: the
    interpolated cost is each pixel's own, to float64 rounding, at every step tried, and one table serves them all."""
    inputs, depths = window
    scored = SteppedCosts(inputs, depths, 1)
    (aif,), (image,) = replace(inputs, frames=inputs.frames[1:]).scored_images
    for delta in (0.05, 0.1, 0.15):
        lens = stepped_lens(_lens(4.0), FOCUS_M, delta)
        assert float(coc_at_inverse(lens, depths).max()) < KINK_LIMIT_PX
        expected = _brute_cost(aif, image, depths, lens, _lens(22.0))
        torch.testing.assert_close(scored.costs(lens), expected, rtol=1e-9, atol=1e-15)
    built = scored.tables["stepped"]
    scored.costs(stepped_lens(_lens(4.0), FOCUS_M, 0.12))
    assert scored.tables["stepped"] is built  # a step within what the table reaches reuses it
    elsewhere = SteppedCosts(inputs, depths.flip(0), 1, shared=scored)  # the same frame at other depths
    torch.testing.assert_close(elsewhere.costs(lens), expected.flip(0), rtol=1e-9, atol=1e-15)
    assert elsewhere.tables["stepped"] is built


@pytest.mark.parametrize("diffracted", [False, True], ids=["disc", "disc and diffraction"])
def test_the_tables_give_the_scorers_costs_aggregated_over_the_window(window, diffracted):
    """Against :func:`costs_at` (the scorer's residuals at hypotheses, its noise weights linear along 1/16 of a piece:
    0.15 % off the brute force's), box-aggregated over 7 px; with diffraction the images are those it scores and the
    noise the whole PSF's. Beyond KINK_LIMIT_PX (CoCs to 17 and 30 px) neither follows the kinks: 1.5 % apart."""
    inputs, depths = window
    if diffracted:
        inputs = replace(inputs, diffraction=Diffraction(PITCH_M, 22.0))
    scored = SteppedCosts(inputs, depths, 7)
    for delta, rtol in ((0.05, 3e-3), (0.12, 3e-3), (0.6, 3e-2), (1.2, 3e-2)):
        lens = stepped_lens(_lens(4.0), FOCUS_M, delta)
        trial = replace(inputs, frames=(replace(inputs.frames[1], lens=lens),))
        torch.testing.assert_close(scored.costs(lens), costs_at(trial, depths, 7), rtol=rtol, atol=1e-12)


@pytest.mark.parametrize("psf", [DiscPSF(), GaussianPSF()], ids=["disc", "gaussian"])
def test_the_grid_holds_every_kink_and_no_wider_step(psf):
    """The table's CoCs: 0, every kink up to KINK_LIMIT_PX, no step wider than TABLE_STEP_PX, beyond the top asked,
    and the same points up to any CoC whatever the top."""
    small, large = coc_grid(psf, 3.2), coc_grid(psf, 20.0)
    assert float(small[0]) == 0.0 and float(small[-1]) >= 3.2 and float(small[-2]) < 3.2
    assert float(large[-1]) >= 20.0
    assert set(psf.kinks_px(KINK_LIMIT_PX)) <= set(large.tolist())
    assert float(large.diff().max()) <= TABLE_STEP_PX + 1e-12 and bool((large.diff() > 0).all())
    torch.testing.assert_close(large[: len(small)], small, rtol=0, atol=0)
