"""Rig calibration: ChArUco views to DSLR and RealSense intrinsics and the DSLR→RealSense pose."""
