"""RealSense averaging, and the pyrealsense2 backend through the SDK's software_device."""

import numpy as np
import pytest

from capture_agent.realsense import RealSenseError, average_depth, capture_depth
from capture_agent.sim.realsense import SimulatedRealSense
from tests.support.agent_helpers import textured_scene

W, H = 64, 48


def test_average_ignores_zeros_and_counts_valid_frames():
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 3000, (5, 7)).astype(np.uint16) for _ in range(9)]
    for f in frames:
        f[rng.random(f.shape) < 0.3] = 0
    depth, count, n = average_depth(iter(frames), 0.001, min_valid_fraction=0.5)
    assert n == 9
    for y in range(5):
        for x in range(7):
            values = [int(f[y, x]) for f in frames if f[y, x] > 0]
            assert count[y, x] == len(values)
            want = 0.0 if len(values) < 4.5 else sum(values) / len(values) * 0.001
            assert depth[y, x] == pytest.approx(want, rel=1e-6)


def test_average_refuses_bad_frames():
    with pytest.raises(RealSenseError, match="no depth frame"):
        average_depth([], 0.001)
    with pytest.raises(RealSenseError, match="uint16"):
        average_depth([np.zeros((2, 2), np.float32)], 0.001)
    with pytest.raises(RealSenseError, match="shape"):
        average_depth([np.zeros((2, 2), np.uint16), np.zeros((3, 2), np.uint16)], 0.001)


def test_simulated_realsense_noise_and_holes():
    scene = textured_scene()
    result = capture_depth(SimulatedRealSense(scene), frames=60)
    valid = result.depth_m > 0
    assert not valid[:4, :6].any()  # no measurement in the source: a hole
    err = (result.depth_m - scene.depth_m)[valid]
    assert abs(err.mean()) < 1e-3 and err.std() < 0.002  # 60-frame average of σ = 2 mm · z²
    assert result.stream.registered_to_dslr and result.frames == 60


rs = pytest.importorskip("pyrealsense2")


def _intrinsics(f, model=rs.distortion.brown_conrady, coeffs=(0.1, -0.05, 0.0, 0.0, 0.01)):
    i = rs.intrinsics()
    i.width, i.height, i.fx, i.fy, i.ppx, i.ppy = W, H, f, f * 1.01, W / 2 + 0.5, H / 2 - 0.5
    i.model, i.coeffs = model, list(coeffs)
    return i


class SoftwareRealSense:
    """A software_device with a depth and a colour sensor, as a D435 presents them."""

    def __init__(self):
        self.device = rs.software_device()
        self.device.register_info(rs.camera_info.name, "Intel RealSense D435 (software)")
        self.device.register_info(rs.camera_info.serial_number, "000042")
        self.depth_sensor = self.device.add_sensor("Stereo Module")
        self.depth_sensor.add_read_only_option(rs.option.depth_units, 0.001)
        self.color_sensor = color_sensor = self.device.add_sensor("RGB Camera")
        stream = rs.video_stream()
        stream.type, stream.index, stream.uid, stream.width, stream.height = rs.stream.depth, 0, 0, W, H
        stream.fps, stream.bpp, stream.fmt, stream.intrinsics = 30, 2, rs.format.z16, _intrinsics(50.0)
        self.depth_profile = self.depth_sensor.add_video_stream(stream).as_video_stream_profile()
        cstream = rs.video_stream()
        cstream.type, cstream.index, cstream.uid, cstream.width, cstream.height = rs.stream.color, 0, 1, W, H
        cstream.fps, cstream.bpp, cstream.fmt, cstream.intrinsics = 30, 3, rs.format.rgb8, _intrinsics(60.0)
        self.color_profile = color_profile = color_sensor.add_video_stream(cstream).as_video_stream_profile()
        extrinsics = rs.extrinsics()
        extrinsics.rotation = [0.0, 1.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 1.0]  # column-major: a 90° turn about z
        extrinsics.translation = [0.015, 0.0, 0.0]
        self.depth_profile.register_extrinsics_to(color_profile, extrinsics)
        self._keep = []

    def inject(self, frames):
        for k, pixels in enumerate(frames):
            self._keep.append(pixels)
            frame = rs.software_video_frame()
            frame.pixels, frame.bpp, frame.stride = pixels, 2, 2 * W
            frame.timestamp, frame.frame_number = k * 33.3, k
            frame.domain, frame.profile = rs.timestamp_domain.hardware_clock, self.depth_profile
            self.depth_sensor.on_video_frame(frame)

    def record(self, path, frames) -> None:
        """A RealSense SDK recording at ``path`` (.db3) of the depth ``frames`` [H, W] uint16 (millimetres)."""
        import gc
        import time

        recorder = rs.recorder(str(path), self.device)
        sensor = recorder.query_sensors()[0]
        sensor.open(self.depth_profile)
        sensor.start(lambda frame: None)
        self.inject(frames)
        time.sleep(0.5)  # the recorder writes from its own thread
        sensor.stop()
        sensor.close()
        del sensor, recorder
        gc.collect()  # the file is complete only once the recorder is gone

    def inject_color(self, rgb):
        self._keep.append(rgb)
        frame = rs.software_video_frame()
        frame.pixels, frame.bpp, frame.stride = rgb, 3, 3 * W
        frame.timestamp, frame.frame_number = 0.0, 0
        frame.domain, frame.profile = rs.timestamp_domain.hardware_clock, self.color_profile
        self.color_sensor.on_video_frame(frame)


class Injecting:
    """The backend, with frames injected into the SDK right after it starts streaming."""

    def __init__(self, backend, device, frames, color=None):
        self.backend, self.device, self.frames, self.color = backend, device, frames, color

    def start(self):
        info = self.backend.start()
        if self.color is not None:
            self.device.inject_color(self.color)
        self.device.inject(self.frames)
        return info

    def color_image(self):
        return self.backend.color_image()

    def depth_frames(self, count):
        return self.backend.depth_frames(count)

    def stop(self):
        self.backend.stop()


def meta_rotation(result):
    return [[round(v) for v in row] for row in result.metadata()["depth_to_color"]["rotation"]]


def test_software_device_averaging_and_calibration_export():
    from capture_agent.realsense import RealSenseCamera

    device = SoftwareRealSense()
    rng = np.random.default_rng(1)
    frames = [rng.integers(900, 1100, (H, W)).astype(np.uint16) for _ in range(20)]
    for f in frames[:12]:
        f[0, 0] = 0  # valid in only 8 of 20 frames: dropped
    backend = RealSenseCamera(device.device, width=W, height=H, fps=30, timeout_s=2.0)
    color = rng.integers(0, 255, (H, W, 3)).astype(np.uint8)
    result = capture_depth(Injecting(backend, device, frames, color), frames=20)
    np.testing.assert_array_equal(result.color, color)
    want, _, _ = average_depth(frames, 0.001)
    np.testing.assert_allclose(result.depth_m, want, rtol=1e-6)
    assert result.depth_m[0, 0] == 0 and result.valid_count[0, 0] == 8
    info = result.stream
    assert info.description == "Intel RealSense D435 (software) (serial 000042)"
    assert info.depth_scale_m == pytest.approx(0.001) and not info.registered_to_dslr
    assert (info.depth.fx, info.depth.cx) == pytest.approx((50.0, 32.5), rel=1e-6)
    assert info.depth.model == "brown_conrady"
    assert info.depth.coeffs == pytest.approx((0.1, -0.05, 0.0, 0.0, 0.01), rel=1e-6)
    assert info.color.fx == pytest.approx(60.0)
    np.testing.assert_allclose(info.depth_to_color.R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-7)
    np.testing.assert_allclose(info.depth_to_color.t, [0.015, 0.0, 0.0], atol=1e-7)
    assert meta_rotation(result) == [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    meta = result.metadata()
    assert meta["frames_averaged"] == 20 and meta["depth_intrinsics"]["width"] == W


def test_software_device_with_sdk_filters_and_a_missing_frame():
    from capture_agent.realsense import RealSenseCamera

    device = SoftwareRealSense()
    frames = [np.full((H, W), 1500, np.uint16) for _ in range(5)]
    backend = RealSenseCamera(device.device, width=W, height=H, filters=("spatial", "temporal"), timeout_s=1.0)
    result = capture_depth(Injecting(backend, device, frames), frames=5, filters=backend.filters)
    assert result.filters == ("spatial", "temporal")
    np.testing.assert_allclose(result.depth_m, 1.5, rtol=1e-3)
    device = SoftwareRealSense()
    backend = RealSenseCamera(device.device, width=W, height=H, timeout_s=0.3)
    with pytest.raises(RealSenseError, match="frame 3 of 3 did not arrive"):
        capture_depth(Injecting(backend, device, frames[:2]), frames=3)


def test_no_device_and_wrong_mode_are_explained():
    from capture_agent.realsense import RealSenseCamera

    if len(rs.context().query_devices()) == 0:
        with pytest.raises(RealSenseError, match="no RealSense connected"):
            RealSenseCamera()
    with pytest.raises(RealSenseError, match="no z16 depth mode 1280×720"):
        RealSenseCamera(SoftwareRealSense().device, width=1280, height=720).start()
    with pytest.raises(ValueError, match="filters"):
        RealSenseCamera(SoftwareRealSense().device, filters=("hole_filling",))
