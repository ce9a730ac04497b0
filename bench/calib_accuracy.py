"""Calibration accuracy on synthetic views, against the true rig, and on views the fit did not see.

Two renderers: ``homography`` (the test suite's: a plane homography, supersampled, no lens distortion) and
``raycast`` (``tests/calib/raycast.py``), written independently of it: every pixel's rays traced back through a
Brown–Conrady lens onto the board, with sensor noise and 8-bit quantisation. Each view set
is solved by ``rig-calib``'s code; printed: the DSLR→RealSense pose error (translation, rotation) with each
camera's own intrinsics fixed and after the joint refinement (what rig-calib writes), the intrinsics' errors,
and rig-calib's own checks, which a user in the field reads without knowing the truth: the pose's spread over
refits on resampled views (:func:`calib.solve.pose_spread`) and the disagreement of views a fit did not see
(:func:`calib.solve.check_on_held_out_views`, a quarter held out).

    python -m bench.calib_accuracy                 # both renderers, about 10 min
    python -m bench.calib_accuracy --renderer raycast --sets 3 --rs-rays 2
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from calib.detect import detect_folder
from calib.solve import calibrate_camera, calibrate_pose, check_on_held_out_views, pose_spread
from tests.calib.raycast import RS_RAYS, write_raycast_views
from tests.calib.test_calibration import DSLR_K, RIG, RS_K, SPEC, write_views


def _errors(pose) -> str:
    got, want = pose.realsense_from_dslr, RIG.from_dslr
    return f"{1000 * np.linalg.norm(got.t - want.t):.3f} mm, {want.inverse().then(got).angle_deg:.3f}°"


def measure(renderer: str, count: int, seed: int, rs_rays: int = RS_RAYS) -> dict[str, float]:
    """One view set: rig-calib's fit on every view against the truth, and its held-out check."""
    with tempfile.TemporaryDirectory() as tmp:
        if renderer == "raycast":
            root = write_raycast_views(Path(tmp), count, seed, rs_rays)
        else:
            root = write_views(Path(tmp), count, seed)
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


SETS = {
    "homography": ((15, 0), (24, 1), (24, 2)),
    "raycast": ((24, 0), (24, 1), (24, 2), (24, 5), (24, 6), (24, 7), (24, 8), (24, 9), (48, 3), (48, 4)),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--renderer", choices=["homography", "raycast", "both"], default="both")
    parser.add_argument("--sets", type=int, default=10, help="view sets per renderer, at most (see SETS)")
    parser.add_argument("--rs-rays", type=int, default=RS_RAYS,
                        help="ray-cast RealSense rays a pixel, per axis (2: point-sampled edges)")  # fmt: skip
    args = parser.parse_args()
    renderers = ["homography", "raycast"] if args.renderer == "both" else [args.renderer]
    for renderer in renderers:
        by_count: dict[int, list[dict[str, float]]] = {}
        for count, seed in SETS[renderer][: args.sets]:
            by_count.setdefault(count, []).append(measure(renderer, count, seed, args.rs_rays))
        for count, results in by_count.items():
            worst = {key: max(r[key] for r in results) for key in results[0]}
            print(f"{renderer}, {count} views, {len(results)} sets: worst pose error {worst['translation_mm']:.3f} mm, "
                  f"{worst['rotation_deg']:.3f}° (floor 0.5 mm, 0.08°); "
                  f"largest spread {worst['spread_deg']:.3f}°")  # fmt: skip


if __name__ == "__main__":
    main()
