"""Which devices are connected, asked without opening them (for ``capture-agent status``)."""

from __future__ import annotations


def detect_devices() -> dict[str, str]:
    """{'camera': ..., 'realsense': ...}: a one-line answer for each, never raising."""
    return {"camera": _camera(), "realsense": _realsense()}


def _camera() -> str:
    try:
        import gphoto2 as gp
    except ImportError as error:
        return f"unknown (python gphoto2 cannot be loaded: {error})"
    try:
        found = gp.Camera.autodetect()
        cameras = [(found.get_name(i), found.get_value(i)) for i in range(found.count())]
    except gp.GPhoto2Error as error:
        return f"unknown ({error})"
    if not cameras:
        return "none detected (connect the DSLR by USB and switch it on)"
    return "; ".join(f"{name} on {port}" for name, port in cameras)


def _realsense() -> str:
    try:
        import pyrealsense2 as rs
    except ImportError as error:
        return f"unknown (pyrealsense2 cannot be loaded: {error}; on Debian 'apt-get install libusb-1.0-0')"
    devices = rs.context().query_devices()
    if len(devices) == 0:
        return "none detected"
    return "; ".join(
        f"{d.get_info(rs.camera_info.name)} (serial {d.get_info(rs.camera_info.serial_number)})" for d in devices
    )
