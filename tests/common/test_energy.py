import numpy as np
import pytest

from defocus_common.energy import energy_factor, energy_normalise


def test_energy_factor_hand_value():
    # AIF f/22 at 1/2 s; blurred f/8 at 1/15 s: (0.5 · 15) · (64 / 484).
    assert energy_factor(1 / 15, 8.0, 0.5, 22.0) == pytest.approx(7.5 * 64 / 484, rel=1e-15)
    assert energy_factor(0.5, 22.0, 0.5, 22.0) == 1.0


def test_energy_normalise_equalises_a_simulated_bracket():
    rng = np.random.default_rng(0)
    radiance = rng.uniform(0.0, 1.0, (6, 5, 3))
    ref_t, ref_n = 0.5, 22.0
    reference_frame = radiance * ref_t / ref_n**2
    for n, t in ((4.0, 1 / 60), (8.0, 1 / 15), (16.0, 0.25)):
        frame = radiance * t / n**2  # a linear sensor collects t / N² of the radiance
        out = energy_normalise(frame, t, n, ref_t, ref_n)
        assert out.dtype == np.float32
        np.testing.assert_allclose(out, reference_frame, rtol=1e-6)


def test_energy_normalise_never_modifies_its_input():
    frame = np.full((2, 2), 3.0)
    out = energy_normalise(frame, 1.0, 8.0, 1.0, 16.0)
    assert np.all(frame == 3.0) and out is not frame
    np.testing.assert_allclose(out, 0.75)
    np.testing.assert_allclose(
        energy_normalise(np.array([[100, 200]], dtype=np.uint16), 2.0, 8.0, 1.0, 8.0), [[50, 100]]
    )


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ((0.0, 8.0, 0.5, 22.0), "exposure_s must be a finite number > 0, got 0.0"),
        ((0.1, -8.0, 0.5, 22.0), "f_number must be a finite number > 0"),
        ((0.1, 8.0, float("inf"), 22.0), "ref_exposure_s must be a finite number > 0"),
        ((0.1, 8.0, 0.5, float("nan")), "ref_f_number must be a finite number > 0"),
    ],
)
def test_energy_rejects_bad_exposure_values(args, message):
    with pytest.raises(ValueError, match=message):
        energy_normalise(np.ones((2, 2)), *args)


def test_energy_rejects_bad_frames():
    with pytest.raises(ValueError, match="frame must hold only finite values"):
        energy_normalise(np.array([1.0, np.nan]), 1.0, 8.0, 1.0, 8.0)
    with pytest.raises(TypeError, match="frame must be a real numeric array"):
        energy_normalise(np.array(["a"]), 1.0, 8.0, 1.0, 8.0)
