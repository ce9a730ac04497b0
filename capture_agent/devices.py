"""The rig's devices: which are connected, asked without opening them, and what the rig's spool holds
(``capture-agent status``); the camera's settings and choices (``capture-agent check-camera``); the devices
opened for a capture, real or simulated (:func:`open_devices`)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from defocus_common.cli.args import terminal_safe

if TYPE_CHECKING:
    from capture_agent.camera.base import Camera
    from capture_agent.realsense import DepthCamera
    from capture_agent.rig import CaptureSettings, Rig


def rig_status(rig_file: Path | None = None, spool_dir: Path | None = None) -> dict[str, Any]:
    """``{"spool": …, "camera": …, "realsense": …}``: the spool of ``spool_dir`` (else the rig's; left out
    without either) with ``exists`` and, where it exists, :meth:`~capture_agent.spool.SpoolState.to_json` and
    its free bytes; each device in one line (:func:`detect_devices`). A ``spool_dir`` that is not there is
    refused (a typo), never created; a rig's spool that is not there yet is reported as such."""
    from capture_agent.rig import read_rig
    from capture_agent.spool import Spool

    doc: dict[str, Any] = {}
    rig_spool = read_rig(rig_file).spool_dir if rig_file is not None and spool_dir is None else None
    if rig_spool is not None and not rig_spool.exists():  # a rig that has not captured yet
        doc["spool"] = {"dir": str(rig_spool), "exists": False}
    elif spool_dir is not None or rig_spool is not None:
        folder = spool_dir or rig_spool
        doc["spool"] = {"dir": str(folder), "exists": True, **Spool(folder, create=False).state().to_json()}
    doc.update(detect_devices())
    return doc


def status_lines(doc: dict[str, Any]) -> list[str]:
    """:func:`rig_status`'s answer in words, a line each."""
    lines = []
    spool = doc.get("spool")
    if spool is not None and not spool["exists"]:
        lines.append(f"spool {spool['dir']}: none yet (the first capture makes it)")
    elif spool is not None:
        lines.append(f"spool {spool['dir']}: {len(spool['pending'])} pending, {len(spool['done'])} uploaded, "
                     f"{len(spool['partial'])} interrupted, {spool['free_bytes'] / 2**30:.1f} GiB free")  # fmt: skip
        lines += [f"  interrupted capture kept in .partial/{terminal_safe(name)} (its RAW files are in raw/)"
                  for name in spool["partial"]]  # fmt: skip
        lines += [f"  pending {terminal_safe(name)}" for name in spool["pending"]]
    return [*lines, f"camera: {doc['camera']}", f"realsense: {doc['realsense']}"]


CAMERA_DETAILS = {"batterylevel": "battery", "lensname": "lens", "autoexposuremode": "mode", "expprogram": "mode",
                  "focusmode": "focus", "serialnumber": "serial", "deviceversion": "firmware"}  # fmt: skip
"""The camera settings a person checks before a bracket, by libgphoto2's widget name, and what to call them."""


def camera_details() -> dict[str, str]:
    """The connected camera in a few words: its description and, where its driver reports them, battery, lens,
    exposure mode, focus mode, serial number and firmware (:data:`CAMERA_DETAILS`)."""
    report = camera_report()
    details = {"camera": report["camera"]}
    for widget, label in CAMERA_DETAILS.items():
        if widget in report["settings"] and label not in details:
            details[label] = report["settings"][widget]
    return details


def camera_report() -> dict[str, Any]:
    """The connected camera's description, current settings and the values it offers, by setting."""
    from capture_agent.camera.gphoto import GPhotoCamera

    camera = GPhotoCamera()
    try:
        choices, settings = camera.choices(), camera.settings()
        return {"camera": camera.description, "settings": settings, "choices": {
            "f_numbers": choices.f_numbers, "exposures_s": choices.exposures_s, "isos": choices.isos,
            "formats": choices.formats}}  # fmt: skip
    finally:
        camera.close()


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

    def firmware(d) -> str:
        info = rs.camera_info.firmware_version
        return f", firmware {d.get_info(info)}" if d.supports(info) else ""

    return "; ".join(
        f"{d.get_info(rs.camera_info.name)} (serial {d.get_info(rs.camera_info.serial_number)}{firmware(d)})"
        for d in devices
    )


def camera_lines(doc: dict[str, Any]) -> list[str]:
    """:func:`camera_report`'s answer in words: the camera, each setting, the values each control offers."""
    lines = [doc["camera"], *(f"  {name} = {value}" for name, value in doc["settings"].items())]
    for key, values in doc["choices"].items():
        shown = ", ".join(f"{v:g}" if isinstance(v, float) else str(v) for v in values)
        lines.append(f"{key}: {shown or '(no control)'}")
    return lines


def open_devices(
    rig: Rig, *, simulate: bool = False, say: Callable[[str], None] = print
) -> tuple[Camera, DepthCamera | None, CaptureSettings]:
    """The rig's camera and RealSense (None when rig.toml turns it off) and the settings to capture with;
    ``simulate``: the simulated rig looking at the shipped RGB-D frame (:func:`~capture_agent.sim.rig.
    simulated_rig_for_capture`). The caller closes the camera."""
    if simulate:
        from capture_agent.sim.rig import simulated_rig_for_capture

        return simulated_rig_for_capture(rig, say)
    from capture_agent.camera.gphoto import GPhotoCamera

    camera = GPhotoCamera()
    depth = None
    if rig.realsense_enabled:
        from capture_agent.realsense import RealSenseCamera

        try:
            depth = RealSenseCamera(filters=rig.realsense_filters)
        except BaseException:
            camera.close()
            raise
    from capture_agent.rig import CaptureSettings

    return camera, depth, CaptureSettings.from_rig(rig)
