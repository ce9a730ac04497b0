"""Real RAW files: the shipped Canon crop decoded against an independent reading of its bytes, the EXIF a body
did not write, damaged copies refused in one line with LibRaw kept quiet."""

import io
import os

import numpy as np
import pytest
import tifffile

from capture_agent.exif import RawFileError, read_exif
from capture_agent.raw import _libraw_quiet, decode_raw, read_header
from tests.support.agent_helpers import dng_bytes
from tests.support.raw_files import canon_bytes, damaged_copies, with_as_shot_neutral, with_exif


def _unpack_canon_mosaic(data: bytes) -> np.ndarray:
    """The Canon crop's mosaic read straight from its strip: 14-bit samples packed MSB first, rows byte-aligned."""
    with tifffile.TiffFile(io.BytesIO(data)) as tif:
        page = tif.pages[0]
        width, height = page.imagewidth, page.imagelength
        start, count = page.dataoffsets[0], page.databytecounts[0]
        assert page.bitspersample == 14 and page.compression == 1 and count * 8 == width * height * 14
        top, left, bottom, right = page.tags[50829].value  # ActiveArea
    bits = np.unpackbits(np.frombuffer(data, np.uint8, count, start)).reshape(-1, 14).astype(np.uint16)
    values = bits @ (1 << np.arange(13, -1, -1, dtype=np.uint16))
    return values.reshape(height, width)[top:bottom, left:right]


def test_the_canon_crop_decodes_to_its_own_bytes():
    data = canon_bytes()
    header = read_header(data, "canon.dng")
    with tifffile.TiffFile(io.BytesIO(data)) as tif:
        neutral = np.array(tif.pages[0].tags[50728].value, float).reshape(3, 2)
    neutral = neutral[:, 0] / neutral[:, 1]
    want_gains = (neutral[1] / neutral[0], 1.0, neutral[1] / neutral[2])  # gain ∝ 1 / AsShotNeutral
    assert header.white_balance == pytest.approx(want_gains, rel=1e-6) and header.white_balance_source == "as shot"
    assert header.sensor_size == (1734, 1156) and header.exif.camera == "Canon EOS Kiss X4"

    frame = decode_raw(data, header.white_balance, name="canon.dng")
    mosaic = _unpack_canon_mosaic(data).astype(np.float64)
    q = (mosaic - 2056.0) / (15000.0 - 2056.0)  # CFAPattern [0, 1, 1, 2]: R G / G B
    want = np.stack(
        [q[0::2, 0::2] * want_gains[0], (q[0::2, 1::2] + q[1::2, 0::2]) / 2, q[1::2, 1::2] * want_gains[2]], -1
    )
    assert frame.rgb.shape == (578, 867, 3)
    np.testing.assert_allclose(frame.rgb, want, rtol=1e-5, atol=1e-6)
    small = decode_raw(data, header.white_balance, (289, 192), name="canon.dng")
    np.testing.assert_allclose(small.rgb.mean(axis=(0, 1)), want.mean(axis=(0, 1)), rtol=1e-4)


def test_exif_the_body_did_not_write_is_none_and_written_values_are_read():
    data = canon_bytes()
    exif = read_header(data, "canon.dng").exif
    assert (exif.f_number, exif.exposure_s, exif.iso, exif.focal_length_m, exif.focus_distance_m) == (None,) * 5
    written = read_exif(with_exif(data, f_number=5.6, exposure_s=1 / 60, iso=200, focal_length_mm=35))
    assert (written.f_number, written.exposure_s, written.iso, written.focal_length_m) == pytest.approx(
        (5.6, 1 / 60, 200, 0.035)
    )
    assert written.sources == {"f_number": "exif", "exposure_s": "exif", "iso": "exif", "focal_length_m": "exif"}


def test_an_unusable_as_shot_balance_falls_back_to_daylight():
    header = read_header(with_as_shot_neutral(canon_bytes(), (0, 1)), "crw-like.dng")
    assert header.white_balance_source == "daylight"
    assert header.white_balance == pytest.approx((2.4728854 / 0.9327881, 1.0, 1.2953286 / 0.9327881), rel=1e-5)


def _sim_dng() -> bytes:
    rng = np.random.default_rng(3)
    return dng_bytes(rng.integers(600, 14000, (64, 96)).astype(np.uint16))


@pytest.mark.parametrize("source", ["canon", "simulated"])
def test_damaged_copies_are_refused_in_one_line_naming_the_file(source, capfd):
    data = canon_bytes() if source == "canon" else _sim_dng()
    for label, blob in damaged_copies(data).items():
        with pytest.raises(RawFileError, match=r"^bad\.dng: ") as caught:
            header = read_header(blob, "bad.dng")
            decode_raw(blob, header.white_balance, name="bad.dng")
        message = str(caught.value)
        assert "\n" not in message and len(message) < 200, (label, message)
        assert ("truncated:" in message) == label.startswith(("cut", "header")), (label, message)
    assert capfd.readouterr().err == ""  # LibRaw's "Unexpected end of file" chatter stays hidden


@pytest.mark.parametrize(
    "data", [b"", b"not a raw file at all", b"\xff\xd8\xff\xe0" + b"\x00" * 4000, b"II*\x00" + b"\x00" * 64]
)
def test_files_that_are_not_raw_are_refused_at_every_entry_point(data):
    with pytest.raises(RawFileError, match="^x.nef: "):
        read_header(data, "x.nef")
    with pytest.raises(RawFileError, match="^x.nef: "):
        decode_raw(data, (1.0, 1.0, 1.0), name="x.nef")


def test_libraw_chatter_is_caught_and_other_stderr_passes(capfd):
    said: list[str] = []
    with _libraw_quiet(said):
        os.write(2, b"unknown file: data corrupted at 1234\n")
        os.write(2, b"progress 3/4\n")
    assert said == ["unknown file: data corrupted at 1234"]
    assert capfd.readouterr().err == "progress 3/4\n"


def test_a_frame_without_exposure_anywhere_says_which_flag_to_pass():
    from capture_agent.frames import Notes, Stated, Taken, process_frame

    taken = Taken(
        "aif", canon_bytes(), "raw/a.dng", "a.dng", Stated(None, 0.25, 100, "the command line", "pass --f-numbers")
    )
    with pytest.raises(RawFileError, match=r"raw/a.dng: records no f-number .* the command line gave none; pass --f-n"):
        process_frame(taken, None, None, Notes())
    frame = process_frame(
        Taken("aif", canon_bytes(), "raw/a.dng", "a.dng", Stated(22.0, 0.25, 100, "the command line")),
        None,
        None,
        Notes(),
    )
    assert (frame.f_number, frame.exposure_s, frame.iso) == (22.0, 0.25, 100)
    assert frame.record["exposure_sources"] == {"f_number": "the command line", "exposure_s": "the command line",
                                                "iso": "the command line"}  # fmt: skip
