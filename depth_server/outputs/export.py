"""Exports of a solved scene: a coloured point cloud (binary PLY) in the DSLR's camera coordinates."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from defocus_common.camera import PinholeCamera
from defocus_common.errors import InputError
from defocus_common.sample import linear_to_srgb8
from defocus_common.scene import SceneInfo


def dslr_camera(info: SceneInfo, size: tuple[int, int]) -> PinholeCamera:
    """The DSLR at the working resolution: from the rig calibration where the scene has one, else the thin
    lens's pinhole (fx = fy = f / s, principal point at the centre, no distortion)."""
    if info.calibration is not None:
        return info.calibration.dslr.scaled_to(size)
    f = info.lens.focal_length_m / info.lens.pixel_pitch_m
    w, h = size
    return PinholeCamera.from_intrinsics(f, f, (w - 1) / 2.0, (h - 1) / 2.0, size)


def write_ply(path: Path, depth_m: np.ndarray, aif_linear: np.ndarray, camera: PinholeCamera) -> int:
    """Write every pixel with depth as a point (x right, y down, z forward, metres) coloured by the sRGB
    AIF image. Binary little-endian PLY: float x, y, z; uchar red, green, blue. Returns the point count."""
    depth = np.asarray(depth_m, np.float64)
    valid = np.isfinite(depth) & (depth > 0)
    rays = camera.rays()[valid]
    z = depth[valid]
    colour = linear_to_srgb8(np.asarray(aif_linear) / max(float(np.percentile(aif_linear, 99.5)), 1e-6))[valid]
    vertex = np.empty(len(z), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")])
    vertex["x"], vertex["y"], vertex["z"] = rays[:, 0] * z, rays[:, 1] * z, z
    vertex["r"], vertex["g"], vertex["b"] = colour[:, 0], colour[:, 1], colour[:, 2]
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment defocus-rig metric depth, DSLR camera coordinates, metres\n"
        f"element vertex {len(z)}\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    with open(path, "xb") as handle:
        handle.write(header.encode("ascii"))
        handle.write(vertex.tobytes())
    return len(z)


def read_ply(path: Path) -> np.ndarray:
    """Read back a PLY written by :func:`write_ply` (for tests and scripts): the structured vertex array."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    if header[:2] != ["ply", "format binary_little_endian 1.0"]:
        raise InputError(f"{path}: not a binary little-endian PLY")
    count = int(next(line for line in header if line.startswith("element vertex")).split()[2])
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")])
    if len(data) - end != count * dtype.itemsize:
        raise InputError(f"{path}: {len(data) - end} bytes of vertices, expected {count * dtype.itemsize}")
    return np.frombuffer(data, dtype=dtype, offset=end, count=count)
