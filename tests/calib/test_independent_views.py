"""rig-calib on views from a renderer it was not written against (``tests/calib/raycast.py``)."""

import numpy as np

from calib.detect import detect_folder
from calib.solve import calibrate_camera, calibrate_pose, check_on_held_out_views
from tests.calib.raycast import write_raycast_views
from tests.calib.test_calibration import RIG, SPEC


def test_the_pose_from_24_ray_cast_views(tmp_path):
    """24 views ray-cast through two distorted lenses, with sensor noise: the DSLR→RealSense pose that rig-calib
    writes (the joint refinement) within 0.5 mm and 0.08° of the true rig (this set: 0.07 mm, 0.014°; rendered
    with 2×2 point samples a pixel it was 0.149° off, the squares' aliased edges moving the RealSense's corners),
    and the views held out of a fit on the others agree with it within their own PnP noise."""
    root = write_raycast_views(tmp_path, 24, seed=2)
    dslr_views, _ = detect_folder(SPEC, root / "dslr")
    rs_views, _ = detect_folder(SPEC, root / "realsense")
    assert len(dslr_views) == len(rs_views) == 24
    dslr, rs = calibrate_camera(dslr_views, "DSLR"), calibrate_camera(rs_views, "RealSense colour")
    joint, _, _ = calibrate_pose(dslr_views, rs_views, dslr, rs)
    got, want = joint.realsense_from_dslr, RIG.from_dslr
    assert np.linalg.norm(got.t - want.t) < 0.0005 and want.inverse().then(got).angle_deg < 0.08
    held = check_on_held_out_views(dslr_views, rs_views)
    assert len(held.per_view) == 6 and held.rotation_deg < 0.15 and held.translation_m < 0.002
