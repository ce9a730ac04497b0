"""The simulator's numpy defocus against the server's torch operator and the brute-force reference."""

import numpy as np
import pytest
import torch

from capture_agent.sim.optics import coc_diameter_px, disc_weight, render_defocus
from defocus_common.lens import PAPER_LENS
from depth_server.optics import render_defocus as server_render
from tests.conftest import depth_for_coc
from tests.support import reference


def _scene(h, w, max_coc, seed):
    rng = np.random.default_rng(seed)
    rgb = rng.uniform(0.0, 1.0, (h, w, 3))
    depth = depth_for_coc(rng.uniform(0.0, max_coc, (h, w)))
    return rgb, depth


def test_coc_and_weight_match_the_reference():
    depth = np.array([0.4, 0.8, 1.6, 3.0])
    want = [reference.coc_px(d, 0.05, 0.8, 8.0, 32e-6) for d in depth]
    np.testing.assert_allclose(coc_diameter_px(depth, PAPER_LENS), want, rtol=1e-12)
    for m in (0.0, 1.0, 1.5, 2.3, 4.0):
        for c in (0.3, 1.0, 3.7, 6.0):
            assert disc_weight(m, np.array(c)) == pytest.approx(reference.disc_weight(m, c))


@pytest.mark.parametrize(("max_coc", "seed"), [(3.0, 0), (7.5, 1)])
def test_matches_bruteforce_scatter(max_coc, seed):
    rgb, depth = _scene(11, 14, max_coc, seed)
    got = render_defocus(rgb, depth, PAPER_LENS)
    coc = coc_diameter_px(depth, PAPER_LENS)[None, None]
    want = reference.scatter_defocus(rgb.transpose(2, 0, 1)[None], coc, "disc")[0].transpose(1, 2, 0)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(("max_coc", "f_number"), [(5.0, 8.0), (12.0, 4.0), (2.0, 16.0)])
def test_cross_checks_the_server_operator(max_coc, f_number):
    """Two independent implementations (numpy scatter here, torch gather on the server) agree."""
    lens = PAPER_LENS.with_f_number(f_number)
    rng = np.random.default_rng(int(f_number))
    rgb = rng.uniform(0.0, 1.0, (40, 52, 3))
    depth = lens.focus_distance_m / (1.0 + rng.uniform(0.0, max_coc, (40, 52)) / lens.coc_scale_px)
    got = render_defocus(rgb, depth, lens)
    image = torch.tensor(rgb.transpose(2, 0, 1)[None], dtype=torch.float64)
    want = server_render(image, torch.tensor(depth[None, None]), lens, backend="torch")[0].numpy().transpose(1, 2, 0)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=2e-6)


def test_in_focus_is_identity_and_flux_is_kept_inside():
    rgb = np.random.default_rng(3).uniform(size=(16, 20, 3))
    np.testing.assert_allclose(render_defocus(rgb, np.full((16, 20), 0.8), PAPER_LENS), rgb, rtol=1e-6)
    padded = np.zeros((40, 40, 3))
    padded[12:28, 10:30] = rgb
    blurred = render_defocus(padded, np.full((40, 40), 0.5), PAPER_LENS)  # CoC ≈ 7.8 px: all light stays in frame
    np.testing.assert_allclose(blurred.sum(axis=(0, 1)), padded.sum(axis=(0, 1)), rtol=1e-5)


def test_bad_inputs_are_named():
    with pytest.raises(ValueError, match="depth_m must be finite"):
        render_defocus(np.zeros((4, 4, 3)), np.zeros((4, 4)), PAPER_LENS)
    with pytest.raises(ValueError, match="shape"):
        render_defocus(np.zeros((4, 4, 3)), np.ones((4, 5)), PAPER_LENS)
    with pytest.raises(ValueError, match=r"\[H, W, C\]"):
        render_defocus(np.zeros((4, 4)), np.ones((4, 4)), PAPER_LENS)
