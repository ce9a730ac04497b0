"""Thin-lens defocus in plain numpy: the simulator's own forward model.

Written from the paper's equations, independently of ``depth_server.optics`` (which computes the same
blur as a gather in torch); the tests hold the two against each other. Here the blur is a scatter:
every source pixel spreads its light over a disc of its own circle of confusion, or over the regular polygon a
diaphragm of that many straight blades leaves (of the disc's area, so of the same light; the server models a disc).
"""

from __future__ import annotations

import math

import numpy as np

from defocus_common.errors import InputError
from defocus_common.lens import ThinLens


def coc_diameter_px(depth_m: np.ndarray, lens: ThinLens) -> np.ndarray:
    """Circle of confusion diameter c(d) = f²/N · |d − F| / (d (F − f) s) in pixels; float64, shape of ``depth_m``."""
    d = np.asarray(depth_m, dtype=np.float64)
    if not np.all(np.isfinite(d)) or np.any(d <= 0):
        raise InputError("depth_m must be finite and > 0 m everywhere (fill holes before rendering)")
    return lens.coc_scale_px * np.abs(d - lens.focus_distance_m) / d


def disc_weight(dist_px: float, coc_px: np.ndarray) -> np.ndarray:
    """The paper's disc with a one-pixel linear rim: 1 inside (c−1)/2, (c+1)/2 − m on the rim, 0 beyond."""
    return np.clip((coc_px + 1.0) / 2.0 - dist_px, 0.0, 1.0)


def _apothem_over_radius(blades: int) -> float:
    """The apothem of a regular polygon of ``blades`` sides over the radius of the disc of its area."""
    return math.sqrt(math.pi / (blades * math.tan(math.pi / blades)))


def aperture_distance(dy: int, dx: int, blades: int) -> float:
    """The distance of the offset (dy, dx) px from the PSF's centre as the aperture's shape measures it: the
    Euclidean one for a round aperture (``blades`` 0); for a regular polygon of ``blades`` sides (a vertex
    straight up) its support function max_k (dx, dy)·n_k scaled so that the polygon where it is ≤ c/2 has the area
    of the disc of diameter c."""
    if blades == 0:
        return math.hypot(dy, dx)
    angles = 2.0 * math.pi * (np.arange(blades) + 0.5) / blades  # the sides' outward normals, a vertex up
    return float(np.max(dx * np.sin(angles) - dy * np.cos(angles))) / _apothem_over_radius(blades)


def render_defocus(rgb: np.ndarray, depth_m: np.ndarray, lens: ThinLens, blades: int = 0) -> np.ndarray:
    """Blur a linear all-in-focus image [H, W, C] seen at depth [H, W] (metres) through ``lens``, whose aperture
    is round (``blades`` 0) or a regular polygon of ``blades`` ≥ 5 sides (:func:`aperture_distance`).

    x_b(i, j) = Σ_(u,v) x(u, v) · h(i − u, j − v; c(d(u, v))), each source pixel's PSF normalised to
    unit sum over the integer offsets. No window cap: the PSF is as large as the CoC. Light scattered
    past the frame is lost (the camera saw nothing beyond it). Returns float32 [H, W, C].
    """
    if blades != 0 and not (isinstance(blades, int) and 5 <= blades <= 32):
        raise InputError(f"blades must be 0 (a round aperture) or an integer in [5, 32], got {blades!r}")
    image = np.asarray(rgb, dtype=np.float64)
    if image.ndim != 3:
        raise InputError(f"rgb must have shape [H, W, C], got {list(image.shape)}")
    h, w, _ = image.shape
    if np.shape(depth_m) != (h, w):
        raise InputError(f"depth_m must have shape {[h, w]} (the image's), got {list(np.shape(depth_m))}")
    coc = coc_diameter_px(depth_m, lens)
    reach = math.ceil((float(coc.max()) + 1.0) / 2.0)  # W = 0 from (c + 1)/2 on
    if blades:  # a polygon's vertices lie beyond the disc of its area, at its apothem over cos(π/n)
        reach = math.ceil(reach * _apothem_over_radius(blades) / math.cos(math.pi / blades))
    measured = [(dy, dx, aperture_distance(dy, dx, blades)) for dy in range(-reach, reach + 1)
                for dx in range(-reach, reach + 1)]  # fmt: skip
    offsets = [(dy, dx, dist) for dy, dx, dist in measured if dist < (coc.max() + 1.0) / 2.0]
    norm = np.zeros((h, w))
    for _, _, dist in offsets:
        norm += disc_weight(dist, coc)
    out = np.zeros_like(image)
    for dy, dx, dist in offsets:
        share = (disc_weight(dist, coc) / norm)[..., None] * image
        # source (u, v) lands on (u + dy, v + dx); keep what stays inside the frame
        ys, yd = slice(max(0, -dy), min(h, h - dy)), slice(max(0, dy), min(h, h + dy))
        xs, xd = slice(max(0, -dx), min(w, w - dx)), slice(max(0, dx), min(w, w + dx))
        out[yd, xd] += share[ys, xs]
    return out.astype(np.float32)
