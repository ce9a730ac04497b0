"""Calibration accuracy on synthetic views: the board rendered at known poses into an 1800×1200 DSLR and a
640×480 RealSense colour camera (anti-aliased, as the test suite renders them), solved by ``rig-calib``'s
code. For each view set it prints the pose error with each camera's own intrinsics fixed (the baseline)
and after the joint refinement ``rig-calib`` does, and the intrinsics' errors.

    python -m bench.calib_accuracy            # about 10 s
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from calib.detect import detect_folder
from calib.solve import calibrate_camera, calibrate_pose
from tests.test_calibration import DSLR_K, RIG, RS_K, SPEC, write_views


def _errors(pose) -> str:
    got, want = pose.realsense_from_dslr, RIG.from_dslr
    return f"{1000 * np.linalg.norm(got.t - want.t):.2f} mm, {want.inverse().then(got).angle_deg:.3f}°"


def main() -> None:
    for count, seed in ((15, 0), (24, 1), (24, 2)):
        with tempfile.TemporaryDirectory() as tmp:
            root = write_views(Path(tmp), count, seed)
            dslr_views, _ = detect_folder(SPEC, root / "dslr")
            rs_views, _ = detect_folder(SPEC, root / "realsense")
        dslr, rs = calibrate_camera(dslr_views, "DSLR"), calibrate_camera(rs_views, "RealSense colour")
        fixed, _, _ = calibrate_pose(dslr_views, rs_views, dslr, rs, refine_intrinsics=False)
        joint, dslr_j, rs_j = calibrate_pose(dslr_views, rs_views, dslr, rs)
        print(f"{count} views (seed {seed}): pose error, intrinsics fixed {_errors(fixed)}; joint {_errors(joint)}")
        for what, got, want in (("DSLR", dslr_j.K, DSLR_K), ("RealSense colour", rs_j.K, RS_K)):
            fx, fy = 100 * (got[0, 0] / want[0, 0] - 1), 100 * (got[1, 1] / want[1, 1] - 1)
            print(f"  {what}: fx {fx:+.3f} %, fy {fy:+.3f} %, "
                  f"principal point ({got[0, 2] - want[0, 2]:+.2f}, {got[1, 2] - want[1, 2]:+.2f}) px")  # fmt: skip


if __name__ == "__main__":
    main()
