"""Depth maps from files a user brings: ``.npy`` (metres), a 16-bit PNG (with its units per metre) or a RealSense
recording. Shared by ``simulate`` and ``import``.

Mistakes that would otherwise surface only as absurd metrics are refused here: depth in millimetres passed as
metres, maps larger than the pixel limit.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from capture_agent.images import open_image
from capture_agent.raw import DEFAULT_MAX_MEGAPIXELS, check_pixel_count
from capture_agent.realsense import DepthCapture, Intrinsics, StreamInfo
from defocus_common.errors import InputError

MAX_PLAUSIBLE_DEPTH_M = 100.0
"""A depth map whose median valid value exceeds this is not in metres (millimetres, most likely)."""


def check_metres(depth_m: np.ndarray, where: str) -> None:
    """Refuse a depth map that is not in metres (finite, ≥ 0, a plausible median)."""
    if not np.isfinite(depth_m).all() or (depth_m < 0).any():
        raise InputError(f"{where}: depth must hold finite values ≥ 0 m (0 = no measurement)")
    valid = depth_m[depth_m > 0]
    if valid.size == 0:
        raise InputError(f"{where}: depth map holds no measurement (all 0)")
    median = float(np.median(valid))
    if median > MAX_PLAUSIBLE_DEPTH_M:
        raise InputError(
            f"{where}: median depth {median:g} is not plausible in metres (millimetres?); .npy depth must be in "
            "metres (divide by 1000), a PNG needs --depth-scale, its units per metre (1000 for millimetres)"
        )


def load_depth_map(path: Path, depth_scale: float | None, max_megapixels: float = DEFAULT_MAX_MEGAPIXELS) -> np.ndarray:
    """Depth in metres [h, w] float32, 0 = no measurement: ``.npy`` in metres, or a single-channel 16-bit PNG
    with ``depth_scale`` units per metre (TUM: 5000, RealSense: 1000); either at most ``max_megapixels``."""
    if path.suffix.lower() == ".npy":
        if depth_scale is not None:
            raise InputError("--depth-scale applies to PNG depth only; .npy depth is in metres")
        try:  # mapped, not read: the header's shape is checked before its data is touched
            depth = np.load(path, mmap_mode="r", allow_pickle=False)
        except FileNotFoundError:
            raise FileNotFoundError(f"{path}: no such file") from None
        except (ValueError, OSError, EOFError) as error:
            raise InputError(f"{path}: not a .npy array, or one cut short ({error})") from None
        if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.number):
            raise InputError(f"{path}: depth must be a 2-D numeric array, got {depth.dtype} {list(depth.shape)}")
        check_pixel_count(depth.shape[1], depth.shape[0], max_megapixels, str(path))
        depth_m = np.array(depth, dtype=np.float32)
    else:
        if depth_scale is None or not depth_scale > 0:
            raise InputError(f"{path}: a PNG depth map needs --depth-scale (units per metre, e.g. 5000 for TUM)")
        with open_image(path, max_megapixels=max_megapixels) as img:
            try:
                raw = np.asarray(img)
            except (OSError, SyntaxError, ValueError) as error:
                raise InputError(f"{path}: its image data could not be decoded ({error})") from None
        if raw.dtype not in (np.uint16, np.int32) or raw.ndim != 2:
            raise InputError(f"{path}: depth PNG must be single-channel 16-bit, got {raw.dtype} {list(raw.shape)}")
        depth_m = raw.astype(np.float32) / np.float32(depth_scale)
    check_metres(depth_m, str(path))
    return depth_m


def depth_capture_from_file(
    path: Path, depth_scale: float | None, intrinsics: tuple[float, float, float, float], *, in_dslr_view: bool,
    max_megapixels: float = DEFAULT_MAX_MEGAPIXELS,
) -> DepthCapture:  # fmt: skip
    """A depth map on disk as the scene's depth: one "frame", ``intrinsics`` (fx, fy, cx, cy) in pixels of the
    map; ``in_dslr_view`` when it is already registered to the DSLR's all-in-focus frame."""
    depth = load_depth_map(path, depth_scale, max_megapixels)
    fx, fy, cx, cy = intrinsics
    if not (fx > 0 and fy > 0):
        raise InputError(f"--depth-intrinsics: fx and fy must be > 0 pixels, got {fx:g}, {fy:g}")
    h, w = depth.shape
    stream = StreamInfo(
        description=f"depth map {path.name}",
        depth_scale_m=1.0 if depth_scale is None else 1.0 / depth_scale,
        depth=Intrinsics(w, h, fx, fy, cx, cy),
        color=None,
        depth_to_color=None,
        registered_to_dslr=in_dslr_view,
    )
    return DepthCapture(depth, (depth > 0).astype(np.uint16), 1, stream, ())


RECORDING_SUFFIXES = (".bag", ".db3")
"""RealSense SDK recordings: rosbag (older SDKs) and rosbag2 SQLite (SDK 2.57 and later)."""


def depth_capture_from_recording(path: Path, frames: int = 60, filters: tuple[str, ...] = ()) -> DepthCapture:
    """Average up to ``frames`` depth frames of a RealSense recording (all it holds, if fewer), played through the
    SDK not in real time, so none is dropped, and averaged as a live capture is; intrinsics and depth units from
    the recording."""
    from capture_agent.realsense import RealSenseCamera, RealSenseError, average_depth

    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        import pyrealsense2 as rs
    except ImportError as error:
        raise RealSenseError(f"pyrealsense2 cannot be loaded ({error}); it plays RealSense recordings") from None
    try:
        device = rs.context().load_device(str(path))
    except RuntimeError as error:
        raise RealSenseError(f"{path}: not a RealSense recording this SDK can play ({error})") from None
    playback = device.as_playback()
    playback.set_real_time(False)
    mode = None
    for sensor in device.query_sensors():
        for profile in sensor.get_stream_profiles():
            if profile.stream_type() == rs.stream.depth and profile.format() == rs.format.z16:
                video = profile.as_video_stream_profile()
                mode = (video.width(), video.height(), profile.fps())
                break
    if mode is None:
        raise RealSenseError(f"{path}: the recording holds no z16 depth stream")
    camera = RealSenseCamera(device, width=mode[0], height=mode[1], fps=mode[2], filters=filters, timeout_s=1.0)
    try:
        info = camera.start()
        try:
            depth, count, n = average_depth(_until_the_end(camera.depth_frames(frames), path), info.depth_scale_m)
        finally:
            camera.stop()
    except RealSenseError:
        raise
    except RuntimeError as error:  # the SDK's own
        raise RealSenseError(f"{path}: the SDK could not play it ({error})") from None
    return DepthCapture(depth_m=depth, valid_count=count, frames=n, stream=info, filters=tuple(filters))


def _until_the_end(frames, path: Path):
    """A recording's frames until ``frames`` were read or the recording ends (no frame within the timeout)."""
    from capture_agent.realsense import RealSenseError

    n = 0
    try:
        for frame in frames:
            n += 1
            yield frame
    except RealSenseError:
        if n == 0:
            raise RealSenseError(f"{path}: the recording holds no depth frame") from None


def depth_for_import(
    path: Path, *, depth_scale: float | None = None, intrinsics: tuple[float, ...] | None = None,
    in_dslr_view: bool = False, max_megapixels: float = DEFAULT_MAX_MEGAPIXELS, frames: int = 60,
    filters: tuple[str, ...] = (),
) -> DepthCapture:  # fmt: skip
    """``import --depth``: a RealSense recording (by its suffix, :data:`RECORDING_SUFFIXES`; ``frames`` averaged
    through ``filters``, the rig's), else a depth map whose pinhole ``intrinsics`` (fx, fy, cx, cy) are given."""
    if path.suffix.lower() in RECORDING_SUFFIXES:
        return depth_capture_from_recording(path, frames, filters)
    if intrinsics is None or len(intrinsics) != 4:
        raise InputError("--depth needs --depth-intrinsics FX,FY,CX,CY (pixels of the depth map)")
    return depth_capture_from_file(
        path, depth_scale, tuple(intrinsics), in_dslr_view=in_dslr_view, max_megapixels=max_megapixels
    )
