"""Every reader of outside files against a corpus of damage built here from real files (the shipped Canon crop and
TUM frame, a simulated scene, a recording of a software RealSense): cut at 10/50/90 %, empty, a wrong magic, huge
headers, all-zero pixels, an unsupported mosaic, nesting no parser's stack holds. Each is refused with the
project's error type in one line naming the file; through ``capture-agent import`` with exit 2 and nothing
published, within a bounded peak memory."""

from __future__ import annotations

import io
import json
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest
import tifffile
from PIL import Image

from capture_agent.depth_file import load_depth_map
from capture_agent.exif import RawFileError
from capture_agent.images import LINEAR, SRGB, decode_image, read_image_header
from capture_agent.raw import decode_raw, read_header
from capture_agent.rig import EXAMPLE_RIG_TOML, read_rig
from defocus_common.calibration import read_calibration
from defocus_common.errors import InputError
from defocus_common.sample import sample_dir
from defocus_common.scene import read_scene
from tests.support.raw_files import canon_bytes, pixel_offset, with_exif

ROOT = Path(__file__).parents[2]
LENS = ["--focal-length-mm", "50", "--focus-m", "1.2", "--pixel-pitch-um", "4.3"]
HUGE = 60000
"""The width and height a forged header claims: 3.6 gigapixels."""


def cuts(data: bytes) -> dict[str, bytes]:
    """The damage every format gets: empty, cut at 10/50/90 %, its first bytes wrong."""
    return {
        "empty": b"",
        "cut at 10 %": data[: len(data) // 10],
        "cut at 50 %": data[: len(data) // 2],
        "cut at 90 %": data[: len(data) * 9 // 10],
        "wrong magic": b"NOTMAGIC" + data[8:],
    }


def refused(call, name: str, errors=(InputError, OSError)) -> str:
    """``call()`` raises one of ``errors`` whose message is one line naming ``name``; returns the message."""
    with pytest.raises(errors) as caught:
        call()
    message = str(caught.value)
    assert "\n" not in message and len(message) < 400, message
    assert name in message, message
    return message


# --- seeds and their damage -----------------------------------------------------------------------------------


def _tag_offset(data: bytes, code: int) -> tuple[int, int]:
    """Where a TIFF tag's value lies in ``data`` (inline or not) and its type's size in bytes."""
    with tifffile.TiffFile(io.BytesIO(data)) as tif:
        tag = tif.pages.first.tags[code]
        return tag.valueoffset, tag.dtype.itemsize if hasattr(tag.dtype, "itemsize") else 4


def _with_tag(data: bytes, code: int, value: int) -> bytes:
    out = bytearray(data)
    offset, size = _tag_offset(data, code)
    struct.pack_into("<I" if size == 4 else "<H", out, offset, value)
    return bytes(out)


def raw_damage() -> dict[str, bytes]:
    data = canon_bytes()
    start = pixel_offset(data)
    mosaic = np.frombuffer(data[start : start + (len(data) - start) // 2 * 2], "<u2")
    black = 2056  # the crop's black level: near-black is black plus read noise
    return {
        **cuts(data),
        "huge header": _with_tag(_with_tag(data, 256, HUGE), 257, HUGE),
        "all-zero pixels": data[:start] + bytes(len(data) - start),
        "near-black pixels": data[:start] + (black + (mosaic & 0x07)).astype("<u2").tobytes(),
        "unsupported mosaic": _with_cfa(data, (1, 1, 1, 1)),
        "rows never written": _rows_at(data, start, black, keep=0.4),
        "f-number 1/1000000": with_exif(data, f_number=(1, 1000000), exposure_s=0.25, iso=100, focal_length_mm=50),
        "f-number 2^32-1": with_exif(data, f_number=(2**32 - 1, 1), exposure_s=0.25, iso=100, focal_length_mm=50),
    }


def _rows_at(data: bytes, start: int, value: int, keep: float) -> bytes:
    """The crop's first ``keep`` of rows, then every row at ``value``, as a decoder fills out a short stream (its
    pixels are 14-bit, packed most significant bit first: four pixels a 7-byte group, 1888 a row)."""
    row_bytes = 1888 * 14 // 8
    group = int(format(value, "014b") * 4, 2).to_bytes(7, "big")
    kept = start + int(keep * 1182) * row_bytes
    return data[:kept] + group * ((len(data) - kept) // 7)


def _with_cfa(data: bytes, pattern: tuple[int, int, int, int]) -> bytes:
    out = bytearray(data)
    offset, _ = _tag_offset(data, 33422)  # CFAPattern: four bytes, inline
    out[offset : offset + 4] = bytes(pattern)
    return bytes(out)


def _png_with_size(data: bytes, width: int, height: int) -> bytes:
    """A PNG whose IHDR claims ``width`` × ``height``, its CRC fixed so that a reader believes it."""
    ihdr = bytearray(data[12:29])  # "IHDR" + 13 bytes of fields
    struct.pack_into(">II", ihdr, 4, width, height)
    return data[:12] + bytes(ihdr) + struct.pack(">I", zlib.crc32(ihdr)) + data[33:]


def _jpeg_with_size(data: bytes, width: int, height: int) -> bytes:
    out = bytearray(data)
    at = next(i for i in range(2, len(out) - 9) if out[i] == 0xFF and out[i + 1] in (0xC0, 0xC1, 0xC2))
    struct.pack_into(">HH", out, at + 5, height, width)
    return bytes(out)


def _tiff_bytes(pixels: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    tifffile.imwrite(buffer, pixels, photometric="rgb" if pixels.ndim == 3 else "minisblack")
    return buffer.getvalue()


def _colour() -> np.ndarray:
    """The shipped TUM frame, cut to 96 × 128: the real image the image seeds come from."""
    return np.asarray(Image.open(sample_dir() / "color.png").convert("RGB"))[:96, :128]


def image_damage(kind: str) -> dict[str, bytes]:
    rgb8 = _colour()
    png = io.BytesIO()
    if kind == SRGB:
        Image.fromarray(rgb8).save(png, format="PNG")
        jpeg = io.BytesIO()
        Image.fromarray(rgb8).save(jpeg, format="JPEG", quality=90)
        tiff = _tiff_bytes(rgb8)
        return {
            **{f"PNG {k}": v for k, v in cuts(png.getvalue()).items()},
            **{f"JPEG {k}": v for k, v in cuts(jpeg.getvalue()).items()},
            **{f"TIFF {k}": v for k, v in cuts(tiff).items()},
            "PNG huge header": _png_with_size(png.getvalue(), HUGE, HUGE),
            "JPEG huge header": _jpeg_with_size(jpeg.getvalue(), HUGE, HUGE),
            "TIFF huge header": _with_tag(_with_tag(tiff, 256, HUGE), 257, HUGE),
            "16-bit PNG as sRGB": _png16(rgb8.astype(np.uint16) * 257),
            "16-bit TIFF as sRGB": _tiff_bytes(rgb8.astype(np.uint16) * 257),
        }
    linear = (rgb8.astype(np.uint16) * 257)[..., ::-1].copy()
    png16 = _png16(linear[..., ::-1])
    tiff16 = _tiff_bytes(linear)
    return {
        **{f"PNG {k}": v for k, v in cuts(png16).items()},
        **{f"TIFF {k}": v for k, v in cuts(tiff16).items()},
        "PNG huge header": _png_with_size(png16, HUGE, HUGE),
        "TIFF huge header": _with_tag(_with_tag(tiff16, 256, HUGE), 257, HUGE),
        "8-bit PNG as linear": _png8(rgb8),
        "grey 16-bit TIFF": _tiff_bytes(linear[..., 0]),
    }


def _png16(rgb16: np.ndarray) -> bytes:
    import cv2

    ok, encoded = cv2.imencode(".png", np.ascontiguousarray(rgb16[..., ::-1]))
    assert ok
    return encoded.tobytes()


def _png8(rgb8: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(rgb8).save(buffer, format="PNG")
    return buffer.getvalue()


def depth_png_damage() -> dict[str, bytes]:
    data = (sample_dir() / "depth.png").read_bytes()
    return {**cuts(data), "huge header": _png_with_size(data, HUGE, HUGE), "all zero": _depth_png(0)}


def _depth_png(value: int) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(np.full((48, 64), value, np.uint16)).save(buffer, format="PNG")
    return buffer.getvalue()


def npy_damage() -> dict[str, bytes]:
    buffer = io.BytesIO()
    np.save(buffer, np.asarray(Image.open(sample_dir() / "depth.png"), np.float32) / 5000)
    data = buffer.getvalue()
    huge = io.BytesIO()
    np.lib.format.write_array_header_1_0(huge, {"descr": "<f4", "fortran_order": False, "shape": (HUGE, HUGE)})
    return {**cuts(data), "huge header": huge.getvalue() + bytes(4096)}


def text_damage(data: bytes, deep: bytes) -> dict[str, bytes]:
    return {
        **cuts(data),
        "not UTF-8": b"\xff\xfe" + data,
        "nested 100000 deep": deep,
        "5 MiB": data + b" " * (5 * 2**20),
    }


# --- the readers, in-process ----------------------------------------------------------------------------------


@pytest.mark.parametrize("label", list(raw_damage()))
def test_every_damaged_raw_file_is_refused_in_one_line(label, capfd):
    blob = raw_damage()[label]

    def read():
        header = read_header(blob, "bad.dng")
        if header.exif.implausible:
            raise RawFileError(next(iter(header.exif.implausible.values())))
        decode_raw(blob, header.white_balance, name="bad.dng")

    message = refused(read, "bad.dng", RawFileError)
    expected = {
        "huge header": "60000×60000 pixels (3600 MP) is over the limit of 64 MP; pass --max-megapixels",
        "all-zero pixels": "holds no image data",
        "near-zero pixels": "holds no picture",
        "unsupported mosaic": "unsupported colour filter",
        "rows never written": "no signal in 710 of its 1156 rows (each holds one value, e.g. row 446: 2056",
        "f-number 1/1000000": "EXIF FNumber is f/1e-06, outside the plausible f/0.5 to f/256",
        "f-number 2^32-1": "EXIF FNumber is f/4.29497e+09, outside the plausible f/0.5 to f/256",
    }
    assert expected.get(label, "") in message, message
    assert capfd.readouterr().err == ""  # neither LibRaw's nor tifffile's chatter reaches the terminal


@pytest.mark.parametrize("kind", [SRGB, LINEAR])
def test_every_damaged_image_file_is_refused_in_one_line_before_decoding_what_it_claims(kind, capfd):
    for label, blob in image_damage(kind).items():

        def read(blob=blob):
            read_image_header(blob, "bad.img")
            decode_image(blob, kind, None, "bad.img")

        message = refused(read, "bad.img")
        if "huge header" in label:
            assert "3600 MP) is over the limit of 64 MP" in message, (label, message)
        if "as sRGB" in label:
            assert "holds 16-bit samples, not 8-bit sRGB; for linear 16-bit or float images pass --linear" in message
        if "as linear" in label:
            assert "8-bit images are sRGB-encoded; pass --srgb instead of --linear" in message
    assert capfd.readouterr().err == ""


def test_linear_16_bit_and_float_images_are_read_as_the_numbers_they_hold():
    rng = np.random.default_rng(4)
    values = rng.integers(0, 65535, (24, 32, 3)).astype(np.uint16)
    for name, blob in (("a.png", _png16(values)), ("a.tif", _tiff_bytes(values))):
        frame = decode_image(blob, LINEAR, None, name)
        np.testing.assert_array_equal(frame.rgb, values.astype(np.float32) / 65535)
        np.testing.assert_array_equal(frame.saturated, (values >= 0.98 * 65535).any(axis=-1))
    floats = rng.uniform(0, 1.5, (24, 32, 3)).astype(np.float32)
    frame = decode_image(_tiff_bytes(floats), LINEAR, (16, 12), "f.tif")
    np.testing.assert_allclose(frame.rgb.mean(axis=(0, 1)), floats.mean(axis=(0, 1)), rtol=1e-5)  # area mean kept
    assert not frame.saturated.any() and frame.downsample == 2.0


def test_every_damaged_depth_map_is_refused_in_one_line(tmp_path):
    for suffix, corpus, scale in ((".png", depth_png_damage(), 5000.0), (".npy", npy_damage(), None)):
        for label, blob in corpus.items():
            path = tmp_path / f"{label.replace(' ', '_').replace('%', 'pc')}{suffix}"
            path.write_bytes(blob)
            message = refused(lambda p=path, s=scale: load_depth_map(p, s), str(path))
            if label == "huge header":  # the PNG's size is checked; the .npy is mapped, not read: it is short
                assert ("3600 MP) is over the limit of 64 MP" if suffix == ".png" else "cut short") in message, message


def test_every_damaged_rig_file_calibration_and_scene_json_is_refused_in_one_line(tmp_path):
    from capture_agent.cli import main

    scene_dir = tmp_path / "scene"
    assert main(["simulate", "-o", str(scene_dir), "--resolution", "64x48", "--f-numbers", "22,8"]) == 0
    scene_json = (scene_dir / "scene.json").read_bytes()
    calibration = json.dumps(read_scene(scene_dir).info.calibration.doc).encode()
    rig = EXAMPLE_RIG_TOML.encode()
    corpora = {
        "rig.toml": (text_damage(rig, b"a = " + b"[" * 100000), read_rig),
        "rig.json": (text_damage(calibration, b"[" * 100000), read_calibration),
    }
    for file, (corpus, reader) in corpora.items():
        for label, blob in corpus.items():
            path = tmp_path / label.replace(" ", "_").replace("%", "pc") / file
            path.parent.mkdir(exist_ok=True)
            path.write_bytes(blob)
            try:
                reader(path)
            except InputError as error:
                assert "\n" not in str(error) and str(path) in str(error), (file, label, error)
                continue
            # a TOML file cut at a line end can still be a valid rig file: then it reads as one, nothing else
            assert file == "rig.toml" and label.startswith("cut"), (file, label)
    for blob in text_damage(scene_json, b"[" * 100000).values():
        (scene_dir / "scene.json").write_bytes(blob)
        refused(lambda: read_scene(scene_dir), "scene.json")


# --- the command line: exit 2, one line, nothing published, bounded memory ------------------------------------


def _import(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    """``capture-agent import`` in a child that reports its peak RSS (MiB) on its last stdout line: VmHWM, its own
    memory's high-water mark (getrusage's ru_maxrss survives exec, so it would report the suite's own)."""
    code = (
        "import re, sys\n"
        "from capture_agent.cli import main\n"
        "try:\n"
        "    code = main(sys.argv[1:])\n"
        "finally:\n"
        "    status = open('/proc/self/status').read()\n"
        "    print(int(re.search(r'VmHWM:\\s+(\\d+)', status).group(1)) // 1024, flush=True)\n"
        "raise SystemExit(code)\n"
    )
    return subprocess.run([sys.executable, "-c", code, "import", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)  # fmt: skip


PEAK_RSS_MIB = 200
"""What a refused import may take at its peak, imports of numpy, OpenCV, PIL and LibRaw included."""


def test_the_import_refuses_each_kind_with_exit_2_one_line_and_nothing_published(tmp_path):
    good = {
        "raw": ("IMG_0001.dng", with_exif(canon_bytes(), f_number=22, exposure_s=1 / 4, iso=100), []),
        "srgb": ("f22.png", _png8(_colour()), ["--srgb"]),
        "linear": ("f22.tif", _tiff_bytes(_colour().astype(np.uint16) * 257), ["--linear"]),
    }
    exposure = ["--f-numbers", "22,8", "--exposures-s", "0.25,0.03", "--iso", "100"]
    cases = {
        "huge RAW": ("raw", raw_damage()["huge header"], "bad.dng"),
        "RAW cut at 10 %": ("raw", raw_damage()["cut at 10 %"], "bad.dng"),
        "12000² PNG": ("srgb", _png_with_size(_png8(_colour()), 12000, 12000), "bad.png"),
        "16-bit PNG as sRGB": ("srgb", _png16(_colour().astype(np.uint16) * 257), "bad.png"),
        "8-bit TIFF as linear": ("linear", _tiff_bytes(_colour()), "bad.tif"),
        "linear PNG cut at 50 %": ("linear", image_damage(LINEAR)["PNG cut at 50 %"], "bad.png"),
    }
    inputs = tmp_path / "in"
    inputs.mkdir()
    peaks = {}
    for label, (kind, blob, name) in cases.items():
        good_name, good_bytes, flags = good[kind]
        (inputs / good_name).write_bytes(good_bytes)
        bad = inputs / name
        bad.write_bytes(blob)
        before = sorted(tmp_path.rglob("*"))
        extra = exposure if kind != "raw" else []
        result = _import(str(inputs / good_name), str(bad), "-o", str(tmp_path / "s"), *LENS, *flags, *extra,
                         cwd=tmp_path)  # fmt: skip
        *_, rss = result.stdout.split()
        peaks[label] = int(rss)
        assert result.returncode == 2, (label, result.stderr)
        assert result.stderr.count("\n") == 1 and result.stderr.startswith("capture-agent import: "), result.stderr
        assert f"{bad}: " in result.stderr and "Traceback" not in result.stderr, (label, result.stderr)
        assert sorted(tmp_path.rglob("*")) == before, label  # nothing published, no staging left
        for path in inputs.iterdir():
            path.unlink()
    print("peak RSS of the refused imports, MiB:", peaks)
    assert max(peaks.values()) < PEAK_RSS_MIB, peaks


def test_damaged_realsense_recordings_are_refused_in_one_line_and_left_as_they_were(tmp_path):
    from tests.agent.test_realsense import H, SoftwareRealSense, W

    recording = tmp_path / "desk.db3"
    SoftwareRealSense().record(recording, [np.full((H, W), 1000 + 10 * k, np.uint16) for k in range(4)])
    bracket = []
    for f_number, exposure_s in ((22, 1 / 4), (8, 1 / 30)):
        bracket.append(tmp_path / f"f{f_number}.dng")
        bracket[-1].write_bytes(with_exif(canon_bytes(), f_number=f_number, exposure_s=exposure_s, iso=100))
    for label, blob in cuts(recording.read_bytes()).items():  # the SDK in a child: a crash there is not ours
        bad = tmp_path / f"{label.replace(' ', '_').replace('%', 'pc')}.db3"
        bad.write_bytes(blob)
        result = _import(*map(str, bracket), "-o", str(tmp_path / "s"), *LENS, "--depth", str(bad), cwd=tmp_path)
        assert result.returncode == 2, (label, result.stderr)
        assert result.stderr.count("\n") == 1, result.stderr
        assert f"{bad}: not a RealSense recording this SDK can play" in result.stderr, result.stderr
        assert bad.read_bytes() == blob and not (tmp_path / "s").exists()  # read only, nothing published
