"""RealSense depth: the narrow depth-camera interface, frame averaging, and the pyrealsense2 backend.

:func:`capture_depth` averages N depth frames (default 60, as in the paper), ignoring zeros (no
depth), and keeps a per-pixel count of valid frames; pixels valid in fewer than half the frames are
dropped (0). The backend talks to the SDK at the sensor level, so a real D4xx and pyrealsense2's
``software_device`` (frames injected through the real SDK, used by the tests) run the same code.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass
from typing import Any, Protocol

import numpy as np

from defocus_common.camera import PinholeCamera, RigidTransform
from defocus_common.errors import InputError

DEFAULT_FRAMES = 60
FILTERS = ("spatial", "temporal")


class RealSenseError(RuntimeError):
    """The depth camera could not be used; the message says what to do."""


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of one stream, pixels; ``model`` and ``coeffs`` as the SDK reports them."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    model: str = "none"
    coeffs: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)

    @property
    def camera(self) -> PinholeCamera:
        """As a :class:`PinholeCamera` (the coefficients applied where the model is OpenCV's Brown–Conrady)."""
        dist = self.coeffs if self.model == "brown_conrady" else None
        return PinholeCamera.from_intrinsics(self.fx, self.fy, self.cx, self.cy, (self.width, self.height), dist)


@dataclass(frozen=True)
class StreamInfo:
    description: str
    depth_scale_m: float
    depth: Intrinsics
    color: Intrinsics | None
    depth_to_color: RigidTransform | None
    registered_to_dslr: bool = False
    """True when the frames are already in the DSLR's view (the simulator); a real RealSense is not."""


@dataclass(frozen=True)
class DepthCapture:
    """Averaged depth: ``depth_m`` [h, w] float32 (0 = invalid), ``valid_count`` [h, w] uint16 frames with depth;
    ``color`` the colour camera's last frame [H, W, 3] uint8 sRGB, where the device has one."""

    depth_m: np.ndarray
    valid_count: np.ndarray
    frames: int
    stream: StreamInfo
    filters: tuple[str, ...]
    color: np.ndarray | None = None

    def metadata(self) -> dict[str, Any]:
        """What the scene records about this capture (JSON-ready)."""
        return {
            "device": self.stream.description,
            "frames_averaged": self.frames,
            "filters": list(self.filters),
            "depth_scale_m": self.stream.depth_scale_m,
            "valid_fraction": float((self.depth_m > 0).mean()),
            "depth_intrinsics": asdict(self.stream.depth),
            "color_intrinsics": None if self.stream.color is None else asdict(self.stream.color),
            "depth_to_color": None if self.stream.depth_to_color is None else self.stream.depth_to_color.to_json(),
        }


class DepthCamera(Protocol):
    """A depth camera: ``start`` it, read raw z16 frames, ``stop`` it."""

    def start(self) -> StreamInfo: ...

    def depth_frames(self, count: int) -> Iterator[np.ndarray]:
        """``count`` frames [h, w] uint16 in units of ``depth_scale_m`` (0 = no depth)."""
        ...

    def color_image(self) -> np.ndarray | None:
        """The latest colour frame [H, W, 3] uint8, or None without a colour stream."""
        ...

    def stop(self) -> None: ...


def average_depth(
    frames: Sequence[np.ndarray] | Iterator[np.ndarray], depth_scale_m: float, min_valid_fraction: float = 0.5
) -> tuple[np.ndarray, np.ndarray, int]:
    """Mean of the non-zero samples of each pixel, in metres; (depth_m, valid_count, frames seen)."""
    if not 0.0 <= min_valid_fraction <= 1.0:
        raise InputError(f"min_valid_fraction must be in [0, 1], got {min_valid_fraction}")
    total = count = None
    n = 0
    for frame in frames:
        z = np.asarray(frame)
        if z.dtype != np.uint16 or z.ndim != 2:
            raise RealSenseError(f"depth frame {n} must be 2-D uint16 (z16), got {z.dtype} {list(z.shape)}")
        if total is None:
            total, count = np.zeros(z.shape, np.float64), np.zeros(z.shape, np.uint16)
        elif z.shape != total.shape:
            raise RealSenseError(f"depth frame {n} has shape {list(z.shape)}, the first had {list(total.shape)}")
        total += z
        count += z > 0
        n += 1
    if n == 0:
        raise RealSenseError("no depth frame arrived")
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(count > 0, total / np.maximum(count, 1), 0.0) * depth_scale_m
    mean[count < min_valid_fraction * n] = 0.0
    return mean.astype(np.float32), count, n


def capture_depth(
    camera: DepthCamera, frames: int = DEFAULT_FRAMES, min_valid_fraction: float = 0.5, filters: Sequence[str] = ()
) -> DepthCapture:
    """Start ``camera``, average ``frames`` depth frames, stop it."""
    if frames < 1:
        raise InputError(f"realsense frames must be ≥ 1, got {frames}")
    info = camera.start()
    try:
        depth, count, n = average_depth(camera.depth_frames(frames), info.depth_scale_m, min_valid_fraction)
        color = camera.color_image()
    finally:
        camera.stop()
    return DepthCapture(depth_m=depth, valid_count=count, frames=n, stream=info, filters=tuple(filters), color=color)


# --- pyrealsense2 backend -------------------------------------------------------------------------


def _intrinsics(rs: Any, profile: Any) -> Intrinsics:
    i = profile.as_video_stream_profile().get_intrinsics()
    model = str(i.model).split(".")[-1]
    return Intrinsics(i.width, i.height, i.fx, i.fy, i.ppx, i.ppy, model, tuple(float(c) for c in i.coeffs))


def _extrinsics(e: Any) -> RigidTransform:
    r = [float(v) for v in e.rotation]  # the SDK stores R column-major
    rows = tuple(tuple(r[col * 3 + row] for col in range(3)) for row in range(3))
    return RigidTransform(np.asarray(rows, np.float64), np.asarray([float(v) for v in e.translation], np.float64))


class RealSenseCamera:
    """A RealSense (or any librealsense device, software devices included) as a :class:`DepthCamera`.

    Args:
        device: a ``pyrealsense2.device``; default the first one connected.
        width, height, fps: the depth mode (default 640×480 z16 at 30 fps, the paper's).
        filters: SDK post-processing applied to every frame before averaging: ``spatial``, ``temporal``.
        timeout_s: how long to wait for each frame.
    """

    def __init__(
        self,
        device: Any = None,
        *,
        width: int = 640,
        height: int = 480,
        fps: int = 30,
        filters: Sequence[str] = (),
        timeout_s: float = 5.0,
    ) -> None:
        try:
            import pyrealsense2 as rs
        except ImportError as error:
            raise RealSenseError(
                f"pyrealsense2 cannot be loaded ({error}); install it with pip, and on Debian/Ubuntu "
                "'apt-get install libusb-1.0-0'"
            ) from None
        unknown = sorted(set(filters) - set(FILTERS))
        if unknown:
            raise InputError(f"realsense filters must be among {FILTERS}, got {unknown}")
        self._rs = rs
        if device is None:
            devices = rs.context().query_devices()
            if len(devices) == 0:
                raise RealSenseError(
                    "no RealSense connected: plug it into a USB 3 port (check 'rs-enumerate-devices'), "
                    "or leave it out of rig.toml ([realsense] enabled = false)"
                )
            device = devices[0]
        self._device = device
        self._mode = (width, height, fps)
        self._filters = [rs.spatial_filter() if f == "spatial" else rs.temporal_filter() for f in filters]
        self.filters = tuple(filters)
        self._timeout_ms = int(timeout_s * 1000)
        self._sensor = self._queue = None
        self._color_sensor = self._color_queue = None

    def _info(self, key: Any, default: str) -> str:
        return self._device.get_info(key) if self._device.supports(key) else default

    def _profile(self, sensor: Any, stream: Any, fmt: Any, exact: bool) -> Any:
        width, height, fps = self._mode
        for profile in sensor.get_stream_profiles():
            if profile.stream_type() != stream or profile.format() != fmt:
                continue
            video = profile.as_video_stream_profile()
            if not exact or (video.width(), video.height(), profile.fps()) == (width, height, fps):
                return profile
        return None

    def start(self) -> StreamInfo:
        rs = self._rs
        depth_profile = color_profile = None
        for sensor in self._device.query_sensors():
            if depth_profile is None:
                depth_profile = self._profile(sensor, rs.stream.depth, rs.format.z16, exact=True)
                self._sensor = sensor if depth_profile is not None else None
            if color_profile is None:
                color_profile = self._profile(sensor, rs.stream.color, rs.format.rgb8, exact=False)
                self._color_sensor = sensor if color_profile is not None else None
        if depth_profile is None:
            width, height, fps = self._mode
            raise RealSenseError(f"the RealSense offers no z16 depth mode {width}×{height} at {fps} fps")
        sensor = self._sensor
        scale = float(sensor.get_option(rs.option.depth_units))
        self._queue = rs.frame_queue(max(64, 2 * self._mode[2]))
        sensor.open(depth_profile)
        sensor.start(self._queue)
        if self._color_sensor is not None and self._color_sensor is not sensor:
            self._color_queue = rs.frame_queue(1)  # keeps the latest frame only
            self._color_sensor.open(color_profile)
            self._color_sensor.start(self._color_queue)
        else:
            self._color_sensor = None
        name = self._info(rs.camera_info.name, "RealSense")
        serial = self._info(rs.camera_info.serial_number, "?")
        return StreamInfo(
            description=f"{name} (serial {serial})",
            depth_scale_m=scale,
            depth=_intrinsics(rs, depth_profile),
            color=None if color_profile is None else _intrinsics(rs, color_profile),
            depth_to_color=None
            if color_profile is None
            else _extrinsics(depth_profile.get_extrinsics_to(color_profile)),
        )

    def depth_frames(self, count: int) -> Iterator[np.ndarray]:
        for n in range(count):
            try:
                frame = self._queue.wait_for_frame(self._timeout_ms)
            except RuntimeError:
                raise RealSenseError(
                    f"RealSense depth frame {n + 1} of {count} did not arrive within {self._timeout_ms} ms "
                    "(USB 2 port or cable? try another port)"
                ) from None
            for block in self._filters:
                frame = block.process(frame)
            yield np.array(frame.get_data(), dtype=np.uint16, copy=True)

    def color_image(self) -> np.ndarray | None:
        if self._color_queue is None:
            return None
        frame = self._color_queue.poll_for_frame()
        if not frame:
            return None
        return np.array(frame.get_data(), dtype=np.uint8, copy=True)

    def stop(self) -> None:
        for sensor in (self._sensor, self._color_sensor):
            if sensor is not None:
                sensor.stop()
                sensor.close()
        self._sensor = self._color_sensor = self._color_queue = None
