"""RAW → linear: DNG round trips through rawpy, linearity, energy balance, saturation, bad files."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from capture_agent.exif import RawFileError, read_exif
from capture_agent.raw import decode_raw, read_header
from capture_agent.sim.sensor import SensorModel
from defocus_common.energy import energy_normalise
from tests.support.agent_helpers import dng_bytes


def test_decode_matches_a_hand_computed_half_size_image():
    sensor = SensorModel()
    rng = np.random.default_rng(0)
    mosaic = rng.integers(sensor.black_level, sensor.white_level - 500, (24, 36)).astype(np.uint16)
    data = dng_bytes(mosaic, sensor)
    wb = read_header(data).white_balance
    r, _, b = sensor.channel_response
    assert wb == pytest.approx((1.0 / r, 1.0, 1.0 / b), rel=1e-4)
    frame = decode_raw(data, wb)
    span = sensor.white_level - sensor.black_level
    want = np.zeros((12, 18, 3))
    for y in range(12):
        for x in range(18):
            q = (mosaic[2 * y : 2 * y + 2, 2 * x : 2 * x + 2].astype(float) - sensor.black_level) / span
            want[y, x] = [q[0, 0] * wb[0], (q[0, 1] + q[1, 0]) / 2, q[1, 1] * wb[2]]
    np.testing.assert_allclose(frame.rgb, want, rtol=1e-5)
    assert frame.downsample == 2.0 and frame.sensor_size == (36, 24) and not frame.saturated.any()


def test_area_downsampling_keeps_the_mean_and_saturation_is_tracked():
    sensor = SensorModel()
    mosaic = (5000 + np.add.outer(np.arange(40) % 5, np.arange(60) % 7)).astype(np.uint16)  # a sensor's rows vary
    mosaic[0:2, 0:2] = sensor.white_level
    frame = decode_raw(dng_bytes(mosaic, sensor), (1.0, 1.0, 1.0), (10, 6))
    assert frame.rgb.shape == (6, 10, 3) and frame.downsample == 6.0
    full = decode_raw(dng_bytes(mosaic, sensor), (1.0, 1.0, 1.0))
    np.testing.assert_allclose(frame.rgb.mean(axis=(0, 1)), full.rgb.mean(axis=(0, 1)), rtol=1e-5)
    assert frame.saturated[0, 0] and frame.saturated.sum() == 1
    with pytest.raises(ValueError, match="at most half the sensor"):
        decode_raw(dng_bytes(mosaic, sensor), (1.0, 1.0, 1.0), (31, 20))


def _flat_frame(sensor, t, n, rng, level=0.4, size=(64, 64)):
    mosaic = sensor.expose(np.full((*size, 3), level), t, n, 100, rng)
    data = dng_bytes(mosaic, sensor, f_number=n, exposure_s=t)
    return data, decode_raw(data, read_header(data).white_balance)


def test_decoding_is_linear_in_exposure():
    sensor, rng = SensorModel(), np.random.default_rng(1)
    _, once = _flat_frame(sensor, 1 / 16, 22.0, rng)
    _, twice = _flat_frame(sensor, 1 / 8, 22.0, rng)
    ratio = twice.rgb.mean(axis=(0, 1)) / once.rgb.mean(axis=(0, 1))
    np.testing.assert_allclose(ratio, 2.0, rtol=0.01)


@pytest.mark.parametrize(("f_number", "exposure_s"), [(8.0, 1 / 30), (4.0, 1 / 125), (16.0, 1 / 8), (11.0, 1 / 15)])
def test_energy_normalisation_matches_the_aif_within_noise(f_number, exposure_s):
    sensor, rng = SensorModel(), np.random.default_rng(2)
    aif_data, aif = _flat_frame(sensor, 0.25, 22.0, rng)
    data, frame = _flat_frame(sensor, exposure_s, f_number, rng)
    ea, eb = read_exif(aif_data), read_exif(data)
    assert (eb.f_number, eb.exposure_s) == pytest.approx((f_number, exposure_s))
    balanced = energy_normalise(frame.rgb, eb.exposure_s, eb.f_number, ea.exposure_s, ea.f_number)
    # the standard error of a 32×32-pixel mean is ≪ 1 %; the snapped shutter is honoured through EXIF
    np.testing.assert_allclose(balanced.mean(axis=(0, 1)), aif.rgb.mean(axis=(0, 1)), rtol=0.01)


def test_exif_is_read_back_and_missing_fields_are_named():
    mosaic = np.full((8, 8), 3000, np.uint16)
    exif = read_exif(dng_bytes(mosaic, iso=400, exposure_s=1 / 250, f_number=5.6, focus_distance_m=None))
    assert (exif.iso, exif.exposure_s, exif.f_number, exif.focal_length_m) == pytest.approx((400, 0.004, 5.6, 0.05))
    assert exif.focus_distance_m is None and exif.taken_at == "2026:12:13 10:00:00"
    assert exif.camera == "defocus-rig Simulated DSLR"
    data = bytearray(dng_bytes(mosaic))
    at = data.find((33437).to_bytes(2, "little"))  # the FNumber tag's id in IFD 0 → an unknown private tag
    data[at : at + 2] = (65000).to_bytes(2, "little")
    assert read_exif(bytes(data)).f_number is None  # read what exists; the caller fills the gap


@pytest.mark.parametrize(
    "data", [b"", b"not a raw file at all", b"II*\x00" + b"\x00" * 64, b"\xff\xd8\xff\xe0" + b"\x00" * 100]
)
def test_garbage_is_refused_clearly(data):
    with pytest.raises(RawFileError):
        read_exif(data)
    with pytest.raises(RawFileError):
        decode_raw(data, (1.0, 1.0, 1.0))


def test_truncated_dng_is_refused():
    data = dng_bytes(np.full((64, 64), 3000, np.uint16))
    with pytest.raises(RawFileError):
        decode_raw(data[:600], (1.0, 1.0, 1.0))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_mutated_dng_headers_fail_cleanly(data):
    """A damaged header either still decodes or raises RawFileError/ValueError — nothing else."""
    good = bytearray(dng_bytes(np.full((16, 16), 3000, np.uint16)))
    for _ in range(data.draw(st.integers(1, 8))):
        good[data.draw(st.integers(0, 700))] = data.draw(st.integers(0, 255))
    blob = bytes(good)
    try:
        read_exif(blob)
    except RawFileError:
        pass
    try:
        frame = decode_raw(blob, (1.0, 1.0, 1.0))
    except (RawFileError, ValueError):
        return
    assert frame.rgb.dtype == np.float32 and frame.rgb.ndim == 3


def test_canon_maker_note_focus_distance():
    from exifread.core.ifd_tag import IfdTag
    from exifread.tags.fields import FieldType

    from capture_agent.exif import _canon_focus_distance_m

    def tag(value):
        return IfdTag(printable=str(value), tag=0, field_type=FieldType.PROPRIETARY, values=value, field_offset=0,
                      field_length=0)  # fmt: skip

    assert _canon_focus_distance_m({"MakerNote SubjectDistance": tag(80)}) == pytest.approx(0.8)
    assert _canon_focus_distance_m({"MakerNote SubjectDistance": tag(0)}) is None
    assert _canon_focus_distance_m({"MakerNote SubjectDistance": tag(65535)}) is None
    assert _canon_focus_distance_m({}) is None
