"""The simulator's numpy defocus against the server's torch operator and the brute-force reference."""

import numpy as np
import pytest
import torch

from capture_agent.sim.optics import coc_diameter_px, disc_weight, render_defocus
from defocus_common.errors import InputError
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


def _point_spread(coc_px: float, blades: int) -> np.ndarray:
    """The simulator's PSF of a single point at the centre of a frame at CoC ``coc_px``."""
    size = 2 * int(coc_px) + 9
    point = np.zeros((size, size, 1))
    point[size // 2, size // 2] = 1.0
    depth = depth_for_coc(np.full((size, size), coc_px))
    return render_defocus(point, depth, PAPER_LENS, blades)[..., 0]


@pytest.mark.parametrize("blades", [5, 6, 9])
def test_a_bladed_aperture_spreads_a_point_over_its_polygon_of_the_discs_area(blades):
    coc = 21.0
    psf = _point_spread(coc, blades)
    c = psf.shape[0] // 2
    assert psf.sum() == pytest.approx(1.0, rel=1e-6)  # the light is kept
    # the polygon by its vertices (one straight up, image y down), independently of the simulator's support function
    apothem = (coc / 2) * np.sqrt(np.pi / (blades * np.tan(np.pi / blades)))
    circumradius = apothem / np.cos(np.pi / blades)
    vertices = [(c - circumradius * np.cos(2 * np.pi * k / blades), c + circumradius * np.sin(2 * np.pi * k / blades))
                for k in range(blades)]  # fmt: skip
    ys, xs = np.mgrid[: psf.shape[0], : psf.shape[1]]
    inside = np.ones(psf.shape, bool)
    for (y0, x0), (y1, x1) in zip(vertices, vertices[1:] + vertices[:1], strict=True):
        # clockwise on screen (x right, y down): the inside lies to the right of each edge, at least a pixel in
        edge = np.hypot(y1 - y0, x1 - x0)
        inside &= ((x1 - x0) * (ys - y0) - (y1 - y0) * (xs - x0)) / edge >= 1.0
    outside = np.ones(psf.shape, bool)
    for (y0, x0), (y1, x1) in zip(vertices, vertices[1:] + vertices[:1], strict=True):
        edge = np.hypot(y1 - y0, x1 - x0)
        outside &= ((x1 - x0) * (ys - y0) - (y1 - y0) * (xs - x0)) / edge > -1.0
    outside = ~outside
    level = psf[c, c]
    np.testing.assert_allclose(psf[inside], level, rtol=1e-6)  # flat over the polygon's inside
    assert np.all(psf[outside] == 0.0)  # nothing a pixel beyond its edges
    column = psf[:, c] > 0
    up, down = column[: c + 1][::-1].argmin(), column[c:].argmin()  # how far the light reaches up and down
    assert up > down if blades % 2 else up == down  # an odd polygon: a vertex up, an edge down
    assert psf.sum() / level == pytest.approx(np.pi * (coc / 2) ** 2, rel=0.03)  # the disc's area


def test_many_blades_make_the_disc_and_a_bad_count_is_named():
    np.testing.assert_allclose(_point_spread(15.0, 32), _point_spread(15.0, 0), atol=2e-4)
    for blades in (3, 4, 33, 2.5):
        with pytest.raises(InputError, match=r"blades must be 0 \(a round aperture\) or an integer in \[5, 32\]"):
            _point_spread(5.0, blades)
