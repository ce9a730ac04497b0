"""The AIF's own defocus: the relative PSF against the brute-force two-step render of the simulator."""

import math

import numpy as np
import pytest
import torch

from capture_agent.sim.optics import render_defocus as sim_render
from defocus_common.lens import PAPER_LENS
from depth_server.optics import coc_diameter_px
from depth_server.optics.relative import (
    RelativeBlur,
    depth_with_coc,
    psf_kernel,
    relative_depth_for_render,
)
from tests.scenes import texture


def _conv_same(image: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    """Zero-padded 'same' convolution by explicit shifts (an independent reference)."""
    r = kernel.shape[0] // 2
    out = np.zeros_like(image, dtype=np.float64)
    h, w = image.shape[:2]
    padded = np.pad(image.astype(np.float64), ((r, r), (r, r), (0, 0)))
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            out += kernel[dy + r, dx + r] * padded[r - dy : r - dy + h, r - dx : r - dx + w]
    return out


@pytest.mark.parametrize("f_number", [8.0, 4.0])
def test_the_relative_psf_reproduces_the_full_blur_better_than_the_alternatives(f_number):
    # A plane at 2.5 m: the truth is the simulator's render at N_b; the AIF its render at f/22. The model
    # blurs that AIF by h(c_rel); the alternatives: the full h(c_b) (the paper's pinhole AIF), and the
    # diameter from second moments alone, c_rel² = c_b² − c_a².
    image = texture(96, 96).astype(np.float64)
    depth = np.full((96, 96), 2.5)
    blurred_lens, aif_lens = PAPER_LENS.with_f_number(f_number), PAPER_LENS.with_f_number(22.0)
    truth = sim_render(image, depth, blurred_lens).astype(np.float64)
    aif = sim_render(image, depth, aif_lens).astype(np.float64)
    c_b = float(coc_diameter_px(torch.tensor(2.5, dtype=torch.float64), blurred_lens))
    c_a = c_b * f_number / 22.0
    relative = RelativeBlur("disc", f_number / 22.0, c_b + 2)
    c_rel = float(relative.relative_coc(torch.tensor(c_b, dtype=torch.float64)))
    reach = math.ceil((c_b + 1) / 2)

    def error(c: float) -> float:
        model = _conv_same(aif, psf_kernel("disc", torch.tensor(c), reach).numpy())
        inner = slice(reach * 2, -reach * 2)
        return float(np.mean((model - truth)[inner, inner] ** 2))

    fitted, full, moments = error(c_rel), error(c_b), error(math.sqrt(c_b**2 - c_a**2))
    assert c_a < c_rel < c_b
    assert fitted < 0.5 * full, (fitted, full)
    assert fitted < 1.05 * moments, (fitted, moments)  # as good in the image as the moment rule; see the depth tests


def test_relative_coc_is_monotone_below_the_full_one_and_near_the_moment_rule_when_large():
    relative = RelativeBlur("disc", 8.0 / 22.0, 40.0)
    c_b = torch.linspace(0.0, 40.0, 161, dtype=torch.float64)
    c_rel = relative.relative_coc(c_b)
    assert bool((c_rel[1:] >= c_rel[:-1]).all()) and bool((c_rel <= c_b + 1e-9).all())
    assert torch.equal(c_rel[c_b <= 1.0], c_b[c_b <= 1.0])  # below a pixel both PSFs are deltas
    big = c_b > 20
    moment = c_b[big] * math.sqrt(1 - (8.0 / 22.0) ** 2)
    assert torch.allclose(c_rel[big], moment, rtol=0.08)


def test_relative_blur_refuses_an_aif_that_is_not_the_narrower_aperture():
    with pytest.raises(ValueError, match="f-number must be below the AIF"):
        RelativeBlur("disc", 22.0 / 8.0, 10.0)


@pytest.mark.parametrize("far", [True, False])
def test_depth_with_coc_inverts_the_thin_lens(far):
    lens = PAPER_LENS.with_f_number(8.0)
    coc = torch.linspace(0.0, 0.95 * lens.coc_scale_px if far else 30.0, 50, dtype=torch.float64)
    depth = depth_with_coc(coc, lens, far)
    assert torch.allclose(coc_diameter_px(depth, lens), coc, atol=1e-9)
    assert bool(((depth >= lens.focus_distance_m) if far else (depth <= lens.focus_distance_m)).all())


def test_gradients_of_the_relative_model_in_float64():
    relative = RelativeBlur("disc", 8.0 / 22.0, 20.0)
    c_b = (torch.rand(12, dtype=torch.float64) * 15 + 1.3).requires_grad_()
    assert torch.autograd.gradcheck(relative.relative_coc, (c_b,))
    lens = PAPER_LENS.with_f_number(8.0)
    depth = (torch.rand(10, dtype=torch.float64) * 2 + 1.2).requires_grad_()
    assert torch.autograd.gradcheck(lambda d: relative_depth_for_render(d, lens, relative), (depth,))
