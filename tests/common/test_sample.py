import numpy as np
import pytest

from defocus_common.sample import fill_invalid_nearest, load_sample_scene, srgb_to_linear


def test_sample_scene_matches_its_documentation():
    scene = load_sample_scene()
    assert scene.rgb_linear.shape == (480, 640, 3) and scene.rgb_linear.dtype == np.float32
    assert 0.0 <= scene.rgb_linear.min() and scene.rgb_linear.max() <= 1.0
    valid = scene.depth_m > 0
    assert valid.mean() == pytest.approx(0.81, abs=0.01)
    assert scene.depth_m[valid].min() == pytest.approx(1.46, abs=0.01)
    assert scene.depth_m.max() == pytest.approx(9.33, abs=0.01)
    np.testing.assert_array_equal(scene.intrinsics, [[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])
    assert "CC BY 4.0" in (scene.source / "SOURCE.md").read_text()


def test_srgb_to_linear_known_points():
    np.testing.assert_allclose(
        srgb_to_linear(np.array([0.0, 0.04045, 0.5, 1.0])), [0.0, 0.0031308, 0.2140411, 1.0], rtol=1e-5
    )


def test_fill_invalid_nearest_matches_bruteforce():
    rng = np.random.default_rng(2)
    depth = rng.uniform(1.0, 4.0, (9, 11)).astype(np.float32)
    depth[rng.uniform(size=depth.shape) < 0.6] = 0.0
    filled = fill_invalid_nearest(depth)
    valid = np.argwhere(depth > 0)
    for (i, j), value in np.ndenumerate(filled):
        nearest = ((valid - (i, j)) ** 2).sum(axis=1).min()
        candidates = {float(depth[a, b]) for a, b in valid if (a - i) ** 2 + (b - j) ** 2 == nearest}
        assert float(value) in candidates
    assert np.all(filled[depth > 0] == depth[depth > 0])


def test_fill_invalid_nearest_needs_one_valid_pixel():
    with pytest.raises(ValueError, match="depth_m has no valid"):
        fill_invalid_nearest(np.zeros((3, 3)))
