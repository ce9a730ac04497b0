"""The z-buffered splat and the chunked reprojection against brute-force loops."""

import numpy as np
import pytest

from defocus_common import reproject
from defocus_common.errors import InputError
from defocus_common.reproject import DepthSplat, pixel_rays, reproject_depth

K = np.array([[80.0, 0.5, 31.5], [0.0, 82.0, 23.5], [0.0, 0.0, 1.0]])
SIZE = (64, 48)


def brute_force_splat(u, v, z, size):
    w, h = size
    out = np.full((h, w), np.inf)
    for ui, vi, zi in zip(u, v, z, strict=True):
        iu, iv = int(np.rint(ui)), int(np.rint(vi))
        if 0 <= iu < w and 0 <= iv < h and np.isfinite(zi) and zi > 0:
            out[iv, iu] = min(out[iv, iu], zi)
    return np.where(np.isfinite(out), out, 0.0).astype(np.float32)


def test_splat_keeps_the_nearest_point_a_pixel_and_skips_what_cannot_land():
    rng = np.random.default_rng(3)
    n = 4000  # about 1.3 points a pixel: many pixels take several
    u, v = rng.uniform(-3, SIZE[0] + 2, n), rng.uniform(-3, SIZE[1] + 2, n)
    z = rng.uniform(0.5, 4.0, n)
    z[::37], z[1::41], z[2::43] = np.nan, -1.0, np.inf
    splat = DepthSplat(SIZE)
    for start in range(0, n, 333):  # chunks that split pixels' points between them
        splat.add(u[start : start + 333], v[start : start + 333], z[start : start + 333])
    np.testing.assert_array_equal(splat.depth(), brute_force_splat(u, v, z, SIZE))
    np.testing.assert_array_equal(DepthSplat(SIZE).add(u, v, z).depth(), splat.depth())


def test_reprojection_in_chunks_matches_one_pass_and_the_loop(monkeypatch):
    rng = np.random.default_rng(5)
    depth = rng.uniform(1.0, 3.0, (SIZE[1], SIZE[0])).astype(np.float32)
    depth[rng.random(depth.shape) < 0.1] = 0.0
    depth[0, :5] = np.nan
    angle = np.deg2rad(4.0)
    r = np.array([[np.cos(angle), 0.0, np.sin(angle)], [0.0, 1.0, 0.0], [-np.sin(angle), 0.0, np.cos(angle)]])
    t = np.array([0.05, -0.02, 0.1])
    rays = pixel_rays(K, SIZE)
    whole = reproject_depth(depth, rays, r, t, K, SIZE)
    monkeypatch.setattr(reproject, "SPLAT_CHUNK", 97)
    chunked = reproject_depth(depth, rays, r, t, K, SIZE)
    np.testing.assert_array_equal(chunked, whole)
    # the loop: every valid pixel as a point, moved and projected one at a time
    u, v, z = [], [], []
    for (row, col), d in np.ndenumerate(depth):
        if np.isfinite(d) and d > 0:
            p = r @ (float(d) * np.array([*rays[row, col], 1.0])) + t
            u.append(K[0, 0] * p[0] / p[2] + K[0, 1] * p[1] / p[2] + K[0, 2])
            v.append(K[1, 1] * p[1] / p[2] + K[1, 2])
            z.append(p[2])
    reference = brute_force_splat(u, v, z, SIZE)
    assert (whole > 0).mean() > 0.5
    np.testing.assert_allclose(whole, reference, rtol=1e-6)
    np.testing.assert_array_equal(whole > 0, reference > 0)


def test_rays_and_depth_must_cover_the_same_pixels():
    with pytest.raises(InputError, match=r"rays \[48, 64\] and depth \[10, 10\]"):
        reproject_depth(np.ones((10, 10)), pixel_rays(K, SIZE), np.eye(3), np.zeros(3), K, SIZE)
