import math

import numpy as np
import pytest
import torch

from defocus_common.lens import PAPER_LENS, ThinLens
from depth_server.optics import coc_diameter_px
from tests.support import reference


def test_paper_lens_coc_hand_values():
    # f²/N = 0.05²/8 = 3.125e-4 m; (F − f) s = 0.75 · 32e-6 = 2.4e-5 m²  →  scale 13.0208 px.
    depth = torch.tensor([0.4, 0.8, 1.6, 3.8], dtype=torch.float64)
    expected = torch.tensor([13.0208333, 0.0, 6.5104167, 10.2796053], dtype=torch.float64)
    torch.testing.assert_close(coc_diameter_px(depth, PAPER_LENS), expected, rtol=0, atol=1e-6)


def test_coc_matches_scalar_reference_over_range():
    depth = np.linspace(0.2, 10.0, 97)
    got = coc_diameter_px(torch.from_numpy(depth), PAPER_LENS).numpy()
    want = [reference.coc_px(d, 0.05, 0.8, 8.0, 32e-6) for d in depth]
    np.testing.assert_allclose(got, want, rtol=1e-12)


def test_coc_zero_at_focus_and_monotone_on_each_side():
    near = torch.linspace(0.1, 0.8, 200, dtype=torch.float64)
    far = torch.linspace(0.8, 50.0, 200, dtype=torch.float64)
    assert coc_diameter_px(torch.tensor(0.8, dtype=torch.float64), PAPER_LENS) == 0
    assert torch.all(torch.diff(coc_diameter_px(near, PAPER_LENS)) < 0)
    assert torch.all(torch.diff(coc_diameter_px(far, PAPER_LENS)) > 0)
    # Far side tends to f² / (N (F − f) s) at infinity.
    assert coc_diameter_px(torch.tensor(1e9, dtype=torch.float64), PAPER_LENS) == pytest.approx(
        PAPER_LENS.coc_scale_px, rel=1e-8
    )


def test_coc_scales_inversely_with_f_number():
    depth = torch.tensor([0.5, 2.0], dtype=torch.float64)
    c8 = coc_diameter_px(depth, PAPER_LENS)
    c4 = coc_diameter_px(depth, PAPER_LENS.with_f_number(4.0))
    torch.testing.assert_close(c4, 2 * c8)


def test_coc_gradcheck_float64():
    depth = torch.tensor([0.3, 0.6, 1.1, 2.5, 3.8], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda d: coc_diameter_px(d, PAPER_LENS), (depth,))


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("focal_length_m", 0.0, "ThinLens.focal_length_m must be a finite number > 0"),
        ("focus_distance_m", -1.0, "ThinLens.focus_distance_m must be a finite number > 0"),
        ("f_number", math.nan, "ThinLens.f_number must be a finite number > 0"),
        ("pixel_pitch_m", math.inf, "ThinLens.pixel_pitch_m must be a finite number > 0"),
        ("focus_distance_m", 0.05, r"ThinLens.focus_distance_m must be > focal_length_m \(0.05 m\)"),
    ],
)
def test_thin_lens_rejects_bad_values(field, value, message):
    kwargs = {"focal_length_m": 0.05, "focus_distance_m": 0.8, "f_number": 8.0, "pixel_pitch_m": 32e-6}
    kwargs[field] = value
    with pytest.raises(ValueError, match=message):
        ThinLens(**kwargs)


def test_thin_lens_rejects_non_numbers():
    with pytest.raises(TypeError, match="ThinLens.f_number must be a real number"):
        ThinLens(0.05, 0.8, "8", 32e-6)
    with pytest.raises(TypeError, match="ThinLens.f_number must be a real number"):
        ThinLens(0.05, 0.8, True, 32e-6)
