"""Rig calibration: a ChArUco board, its detection, DSLR and RealSense intrinsics, and the DSLR→RealSense pose.

Output: one rig calibration file (``defocus_common.calibration``, version 1) that ``rig.toml``
references and the capture agent copies into every scene. CLI: ``rig-calib``.
"""
