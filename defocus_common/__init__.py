"""Pieces shared by the capture agent, the depth server and rig-calib — never torch, so the agent can import them on a
single-board computer: numpy, OpenCV for the camera model (``camera``, ``calibration``), Pillow and scipy for the
sample scene. Holds the scene format, the thin lens, the rig calibration, the wire encoding, the solve options and
result files, input validation, energy normalisation, the shipped sample RGB-D frame, and (``cli``) what the three
command lines share.
"""
