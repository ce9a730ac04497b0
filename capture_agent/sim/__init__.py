"""The simulated rig: a physical stand-in for the DSLR and the RealSense, for tests and the demo.

It renders each aperture of a bracket from an RGB-D pair with its own numpy thin-lens model
(:mod:`capture_agent.sim.optics`, independent of the server's torch code), exposes it on a noisy
RGGB sensor (:mod:`capture_agent.sim.sensor`), writes real DNG files with EXIF
(:mod:`capture_agent.sim.dng`) and serves them through the camera interface
(:mod:`capture_agent.sim.camera`); :mod:`capture_agent.sim.realsense` plays the depth camera.
"""
