"""Calibration accuracy on synthetic views: the board rendered at 15 known poses into a 1800×1200 DSLR
and a 640×480 RealSense colour camera (the test suite's views), solved by ``rig-calib``'s code.

Prints the recovered intrinsics' errors, the pose's translation and rotation errors, and the RMS.

    python -m bench.calib_accuracy
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import cv2
import numpy as np

from calib.solve import solve_rig
from defocus_common.calibration import parse_calibration, rotation_angle_deg
from tests.test_calibration import DSLR_K, DSLR_SIZE, PX_PER_M, RIG, RS_K, RS_SIZE, SPEC, render, views


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        (root / "dslr").mkdir()
        (root / "realsense").mkdir()
        board = SPEC.image(PX_PER_M)
        for i, (rotation, translation) in enumerate(views()):
            cv2.imwrite(str(root / "dslr" / f"v{i:02d}.png"), render(board, DSLR_K, DSLR_SIZE, rotation, translation))
            rs_view = render(board, RS_K, RS_SIZE, RIG.R @ rotation, RIG.R @ translation + RIG.t)
            cv2.imwrite(str(root / "realsense" / f"v{i:02d}.png"), rs_view)
        doc, report = solve_rig(SPEC, root / "dslr", root / "realsense")
    print("\n".join(report))
    cal = parse_calibration(doc)
    for what, got, want in (("DSLR", cal.dslr.K, DSLR_K), ("RealSense colour", cal.realsense_color.K, RS_K)):
        fx, fy = 100 * (got[0, 0] / want[0, 0] - 1), 100 * (got[1, 1] / want[1, 1] - 1)
        print(f"{what}: fx {fx:+.3f} %, fy {fy:+.3f} %, "
              f"principal point ({got[0, 2] - want[0, 2]:+.2f}, {got[1, 2] - want[1, 2]:+.2f}) px")  # fmt: skip
    print(f"pose: translation error {1000 * np.linalg.norm(cal.t - RIG.t):.2f} mm, "
          f"rotation error {rotation_angle_deg(cal.R @ RIG.R.T):.3f}°")  # fmt: skip


if __name__ == "__main__":
    main()
