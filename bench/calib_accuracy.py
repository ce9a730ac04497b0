"""Calibration accuracy on synthetic views, against the true rig, and on views the fit did not see.

Two renderers: ``homography`` (the test suite's: a plane homography, supersampled, no lens distortion) and
``raycast``, written independently of it: every pixel's ray traced back through a Brown–Conrady lens (OpenCV's
``undistortPoints``) onto the board, 2×2 rays a pixel, with sensor noise and 8-bit quantisation. Each view set
is solved by ``rig-calib``'s code; printed: the DSLR→RealSense pose error (translation, rotation) with each
camera's own intrinsics fixed and after the joint refinement (what rig-calib writes), the intrinsics' errors,
and rig-calib's own checks, which a user in the field reads without knowing the truth: the pose's spread over
refits on resampled views (:func:`calib.solve.pose_spread`) and the disagreement of views a fit did not see
(:func:`calib.solve.check_on_held_out_views`, a quarter held out).

    python -m bench.calib_accuracy                 # both renderers, about 6 min
    python -m bench.calib_accuracy --renderer raycast --sets 1
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import cv2
import numpy as np

from calib.detect import detect_folder
from calib.solve import calibrate_camera, calibrate_pose, check_on_held_out_views, pose_spread
from tests.calib.test_calibration import DSLR_K, DSLR_SIZE, PX_PER_M, RIG, RS_K, RS_SIZE, SPEC, views, write_views

DSLR_DIST = np.array([-0.09, 0.05, 0.0004, -0.0003, -0.01])
"""The ray-cast DSLR's lens: a 50 mm-like barrel, with some k3 and decentring."""
RS_DIST = np.array([0.12, -0.25, 0.0006, 0.0002, 0.1])
"""The ray-cast RealSense colour lens (the SDK reports Brown–Conrady coefficients of this order)."""
NOISE_DN = 1.5


def _rays(k: np.ndarray, dist: np.ndarray, size: tuple[int, int], rays: int) -> list[np.ndarray]:
    """For each of ``rays``² sub-pixel offsets, every pixel's ray through the lens as normalised undistorted
    coordinates [H·W, 2] (OpenCV's iterative undistortPoints): the same for every view of one camera."""
    w, h = size
    offsets = (np.arange(rays) + 0.5) / rays - 0.5
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-12)
    return [
        cv2.undistortPoints(np.stack([xs + dx, ys + dy], -1).reshape(-1, 1, 2), k, dist, criteria=criteria).reshape(
            -1, 2
        )
        for dy in offsets
        for dx in offsets
    ]


def raycast(board: np.ndarray, rays: list[np.ndarray], size: tuple[int, int], rotation: np.ndarray,
            translation: np.ndarray, rng: np.random.Generator) -> np.ndarray:  # fmt: skip
    """The board (uint8, PX_PER_M pixels per metre, pixel i's centre at (i + ½)/PX_PER_M) seen along ``rays``
    (:func:`_rays`): each ray met with the board plane, the board sampled there, the rays of a pixel averaged,
    sensor noise added, quantised to 8 bits."""
    w, h = size
    plane = np.linalg.inv(np.c_[rotation[:, :2], translation])  # normalised image → board (metres)
    total = np.zeros((h, w))
    for normal in rays:
        on_board = plane @ np.c_[normal, np.ones(len(normal))].T
        map_x = (on_board[0] / on_board[2] * PX_PER_M - 0.5).astype(np.float32).reshape(h, w)
        map_y = (on_board[1] / on_board[2] * PX_PER_M - 0.5).astype(np.float32).reshape(h, w)
        total += cv2.remap(board, map_x, map_y, cv2.INTER_LINEAR, borderValue=255).astype(np.float64)
    image = total / len(rays) + rng.normal(0.0, NOISE_DN, (h, w))
    return np.clip(np.round(image), 0, 255).astype(np.uint8)


def write_raycast_views(root: Path, count: int, seed: int) -> Path:
    (root / "dslr").mkdir()
    (root / "realsense").mkdir()
    board = SPEC.image(PX_PER_M)
    rng = np.random.default_rng(100 + seed)
    pose = RIG.from_dslr
    dslr_rays, rs_rays = _rays(DSLR_K, DSLR_DIST, DSLR_SIZE, 2), _rays(RS_K, RS_DIST, RS_SIZE, 2)
    for i, (rotation, translation) in enumerate(views(count, seed)):
        dslr = raycast(board, dslr_rays, DSLR_SIZE, rotation, translation, rng)
        rs = raycast(board, rs_rays, RS_SIZE, pose.R @ rotation, pose.R @ translation + pose.t, rng)
        cv2.imwrite(str(root / "dslr" / f"view{i:02d}.png"), dslr)
        cv2.imwrite(str(root / "realsense" / f"view{i:02d}.png"), rs)
    return root


def _errors(pose) -> str:
    got, want = pose.realsense_from_dslr, RIG.from_dslr
    return f"{1000 * np.linalg.norm(got.t - want.t):.3f} mm, {want.inverse().then(got).angle_deg:.3f}°"


def measure(renderer: str, count: int, seed: int) -> dict[str, float]:
    """One view set: rig-calib's fit on every view against the truth, and its held-out check."""
    with tempfile.TemporaryDirectory() as tmp:
        write = write_raycast_views if renderer == "raycast" else write_views
        root = write(Path(tmp), count, seed)
        dslr_views, _ = detect_folder(SPEC, root / "dslr")
        rs_views, _ = detect_folder(SPEC, root / "realsense")
    dslr, rs = calibrate_camera(dslr_views, "DSLR"), calibrate_camera(rs_views, "RealSense colour")
    fixed, _, _ = calibrate_pose(dslr_views, rs_views, dslr, rs, refine_intrinsics=False)
    joint, dslr_j, rs_j = calibrate_pose(dslr_views, rs_views, dslr, rs)
    check = check_on_held_out_views(dslr_views, rs_views)
    spread = pose_spread(dslr_views, rs_views, joint)
    print(f"{renderer}, {count} views (seed {seed}): pose error, intrinsics fixed {_errors(fixed)}; joint "
          f"{_errors(joint)}; spread over {spread.samples} refits {spread.rotation_deg:.3f}°, "
          f"{1000 * spread.translation_m:.2f} mm; {len(check.per_view)} views held out of a fit on "
          f"{check.fitted_views} disagree by {check.rotation_deg:.3f}° (median)")  # fmt: skip
    for what, got, truth in (("DSLR", dslr_j.K, DSLR_K), ("RealSense colour", rs_j.K, RS_K)):
        fx, fy = 100 * (got[0, 0] / truth[0, 0] - 1), 100 * (got[1, 1] / truth[1, 1] - 1)
        print(f"  {what}: fx {fx:+.3f} %, fy {fy:+.3f} %, "
              f"principal point ({got[0, 2] - truth[0, 2]:+.2f}, {got[1, 2] - truth[1, 2]:+.2f}) px")  # fmt: skip
    got, want = joint.realsense_from_dslr, RIG.from_dslr
    return {
        "translation_mm": 1000 * float(np.linalg.norm(got.t - want.t)),
        "rotation_deg": want.inverse().then(got).angle_deg,
        "spread_deg": spread.rotation_deg,
    }


SETS = {"homography": ((15, 0), (24, 1), (24, 2)), "raycast": ((24, 0), (24, 1), (24, 2), (48, 3), (48, 4))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--renderer", choices=["homography", "raycast", "both"], default="both")
    parser.add_argument("--sets", type=int, default=5, help="view sets per renderer, at most (see SETS)")
    args = parser.parse_args()
    renderers = ["homography", "raycast"] if args.renderer == "both" else [args.renderer]
    for renderer in renderers:
        by_count: dict[int, list[dict[str, float]]] = {}
        for count, seed in SETS[renderer][: args.sets]:
            by_count.setdefault(count, []).append(measure(renderer, count, seed))
        for count, results in by_count.items():
            worst = {key: max(r[key] for r in results) for key in results[0]}
            print(f"{renderer}, {count} views, {len(results)} sets: worst pose error {worst['translation_mm']:.3f} mm, "
                  f"{worst['rotation_deg']:.3f}° (floor 0.5 mm, 0.08°); "
                  f"largest spread {worst['spread_deg']:.3f}°")  # fmt: skip


if __name__ == "__main__":
    main()
