import math

import numpy as np
import pytest

from depth_server.evaluation.metrics import depth_metrics


def test_hand_computed_values():
    gt = np.array([[1.0, 2.0], [4.0, 0.0]])  # the 0 is invalid
    pred = np.array([[1.1, 1.5], [8.0, 3.0]])
    m = depth_metrics(pred, gt)
    assert m.valid_pixels == 3
    assert m.abs_rel == pytest.approx((0.1 / 1 + 0.5 / 2 + 4.0 / 4) / 3)
    assert m.rmse_m == pytest.approx(math.sqrt((0.01 + 0.25 + 16.0) / 3))
    assert m.log10 == pytest.approx((abs(math.log10(1.1)) + abs(math.log10(0.75)) + math.log10(2.0)) / 3)
    # ratios 1.1, 1.333, 2.0 against 1.25, 1.5625, 1.953
    assert (m.delta1, m.delta2, m.delta3) == pytest.approx((1 / 3, 2 / 3, 2 / 3))


def test_pixels_invalid_in_either_map_or_out_of_range_are_left_out():
    gt = np.array([1.0, 2.0, np.nan, 3.0, 9.0])
    pred = np.array([1.0, 0.0, 1.0, 3.3, 9.0])
    m = depth_metrics(pred, gt, max_depth_m=5.0)
    assert m.valid_pixels == 2
    assert m.abs_rel == pytest.approx(0.05)


def test_perfect_prediction():
    gt = np.random.default_rng(0).uniform(0.3, 3.8, (7, 9))
    m = depth_metrics(gt.copy(), gt)
    assert (m.abs_rel, m.rmse_m, m.log10, m.delta1, m.delta3) == (0.0, 0.0, 0.0, 1.0, 1.0)


def test_bad_inputs():
    with pytest.raises(ValueError, match="same shape"):
        depth_metrics(np.ones((2, 2)), np.ones((2, 3)))
    with pytest.raises(ValueError, match="no pixel is valid"):
        depth_metrics(np.ones((2, 2)), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="min_depth_m < max_depth_m"):
        depth_metrics(np.ones(2), np.ones(2), min_depth_m=3.0, max_depth_m=1.0)
