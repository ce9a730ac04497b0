"""The similarity resampler against analytic images evaluated at the mapped points."""

import math

import numpy as np
import pytest

from defocus_common.errors import InputError
from defocus_common.resample import Similarity, sample

H, W = 72, 96


def _smooth(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Band-limited in practice (σ 5 px), far from the borders."""
    return np.exp(-((x - 55.0) ** 2 + (y - 38.0) ** 2) / (2 * 5.0**2)) + 0.5 * np.exp(
        -((x - 30.0) ** 2 + (y - 30.0) ** 2) / (2 * 4.0**2)
    )


def _grid() -> tuple[np.ndarray, np.ndarray]:
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    return x, y


@pytest.mark.parametrize(
    "similarity",
    [
        Similarity((1.5, -0.7)),
        Similarity(rotation_deg=0.6),
        Similarity(scale=1.012),
        Similarity((0.3, 0.2), -0.4, 0.995),
        Similarity((-2.25, 3.5), 1.5, 1.0),
    ],
)
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_sample_evaluates_the_image_at_the_mapped_points(similarity, dtype):
    x, y = _grid()
    centre = np.array([(W - 1) / 2, (H - 1) / 2])
    mapped = np.einsum("ij,jhw->ihw", similarity.matrix(), np.stack([x - centre[0], y - centre[1]]))
    mapped += (centre + np.asarray(similarity.shift_px))[:, None, None]
    out = sample(_smooth(x, y)[..., None], similarity, dtype)[..., 0]
    assert out.dtype == dtype
    np.testing.assert_allclose(out[8:-8, 8:-8], _smooth(mapped[0], mapped[1])[8:-8, 8:-8], atol=2e-5)
    if dtype is np.float32:  # its transforms in single precision: within a millionth of the peak of the double ones
        double = sample(_smooth(x, y)[..., None], similarity)[..., 0]
        assert np.abs(out - double).max() < 2e-6 * np.abs(double).max()


def test_the_rotation_is_counter_clockwise_as_seen():
    # sampling at R(θ)x: the content turns clockwise as seen, so a point right of the centre moves down
    x, y = _grid()
    image = np.exp(-((x - 70.0) ** 2 + (y - 35.5) ** 2) / (2 * 2.5**2))[..., None]
    out = sample(image, Similarity(rotation_deg=5.0))[..., 0]
    cy = float((y * out).sum() / out.sum())
    radius = 70.0 - (W - 1) / 2
    assert cy == pytest.approx(35.5 + radius * math.sin(math.radians(5.0)), abs=0.02)


def test_the_inverse_undoes_it_and_identity_changes_nothing():
    x, y = _grid()
    image = np.stack([_smooth(x, y), _smooth(x + 5, y + 3)], axis=-1)
    s = Similarity((0.8, -1.7), 0.35, 1.004)
    back = sample(sample(image, s), s.inverse())
    np.testing.assert_allclose(back[12:-12, 12:-12], image[12:-12, 12:-12], atol=1e-4)
    np.testing.assert_array_equal(sample(image, Similarity()), image)


def test_an_integer_shift_moves_pixels_exactly():
    image = np.random.default_rng(0).uniform(size=(20, 30, 3))
    out = sample(image, Similarity((2.0, -3.0)))  # out(x, y) = image(x + 2, y − 3)
    np.testing.assert_allclose(out[3:, :-2], image[:-3, 2:], atol=1e-9)


def test_largest_motion_is_at_a_corner():
    s = Similarity((0.0, 0.0), 0.1)
    half_diagonal = math.hypot((W - 1) / 2, (H - 1) / 2)
    assert s.largest_motion_px((H, W)) == pytest.approx(2 * half_diagonal * math.sin(math.radians(0.05)), rel=1e-9)


def test_an_image_without_channels_is_refused():
    with pytest.raises(InputError, match=r"image must have shape \[H, W, C\]"):
        sample(np.zeros((4, 4)), Similarity((1.0, 0.0)))
    with pytest.raises(InputError, match=r"dtype must be float32 or float64, got .*float16"):
        sample(np.zeros((4, 4, 1)), Similarity((1.0, 0.0)), np.float16)


def test_the_distance_of_two_poses_is_that_of_their_farthest_pixel():
    a, b = Similarity((1.0, 0.0)), Similarity((1.0, 0.0), 0.1)
    assert a.distance_px(a, (H, W)) == 0.0
    assert a.distance_px(b, (H, W)) == pytest.approx(Similarity(rotation_deg=0.1).largest_motion_px((H, W)))
