"""``capture-agent import``: brackets of real and simulated RAW files, sRGB pairs and depth maps, run as a user
types them (a subprocess), with the one-line refusals a user meets."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from defocus_common.scene import read_scene, reference_name
from tests.support.raw_files import canon_bytes, damaged_copies, with_exif

ROOT = Path(__file__).parents[2]
LENS = ["--focal-length-mm", "50", "--focus-m", "1.2", "--pixel-pitch-um", "4.3"]


def agent(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "capture_agent.cli", *args], cwd=cwd, capture_output=True, text=True, timeout=300
    )


def one_line_error(result: subprocess.CompletedProcess, command: str = "import") -> str:
    assert result.returncode == 2, (result.stdout, result.stderr)
    assert result.stderr.count("\n") == 1 and result.stderr.startswith(f"capture-agent {command}: "), result.stderr
    assert "Traceback" not in result.stderr
    return result.stderr


@pytest.fixture()
def canon_bracket(tmp_path):
    """Two copies of the real Canon crop, as a body that records its EXIF would have written them."""
    aif = tmp_path / "IMG_0001.dng"
    blurred = tmp_path / "IMG_0002.dng"
    blurred.write_bytes(with_exif(canon_bytes(), f_number=8, exposure_s=1 / 30, iso=100))
    aif.write_bytes(with_exif(canon_bytes(), f_number=22, exposure_s=1 / 4, iso=100))
    return [aif, blurred]


def test_a_real_canon_bracket_becomes_a_scene(tmp_path, canon_bracket):
    before = [p.read_bytes() for p in canon_bracket]
    out = tmp_path / "desk"
    # the blurred file first: the order given does not matter, the f-numbers do
    result = agent("import", str(canon_bracket[1]), str(canon_bracket[0]), "-o", str(out), *LENS, "--json")
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)["scene_dir"] == str(out)
    scene = read_scene(out)
    assert [(f.role, f.f_number, f.exposure_s, f.iso) for f in scene.info.frames] == [
        ("aif", 22.0, 0.25, 100.0), ("blurred", 8.0, pytest.approx(1 / 30), 100.0)]  # fmt: skip
    lens = scene.info.lens
    assert (lens.focal_length_m, lens.focus_distance_m) == (0.05, 1.2)
    assert lens.pixel_pitch_m == pytest.approx(4.3e-6 * 2)  # half size: one pixel per Bayer quad
    capture = scene.info.extra["capture"]
    assert capture["radiometry"] == "raw" and capture["camera"] == "Canon EOS Kiss X4" and capture["imported"]
    assert capture["focus_distance_source"] == "the command line"
    # identical pixels, so the blurred frame is the AIF times (t_aif / t) · (N² / N_aif²)
    factor = (0.25 * 30) * 64 / 484
    assert scene.info.blurred[0].energy_factor == pytest.approx(factor)
    np.testing.assert_allclose(scene.image(scene.info.blurred[0]), scene.aif_image * factor, rtol=1e-6)
    assert (out / "raw" / "01_f22.dng").read_bytes() == before[0]  # copies, byte for byte
    assert [p.read_bytes() for p in canon_bracket] == before  # the originals are only read
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())


def test_values_the_files_lack_come_from_the_flags_or_are_asked_for(tmp_path):
    bare = [tmp_path / "a.dng", tmp_path / "b.dng"]
    for path in bare:
        path.write_bytes(canon_bytes())  # Magic Lantern wrote zeros for the exposure and the lens
    err = one_line_error(agent("import", str(tmp_path), "-o", str(tmp_path / "s")))
    assert err.startswith("capture-agent import: the files' EXIF lacks values the import needs; pass ")
    for ask in ("the f-number of a.dng, b.dng (--f-numbers, one per file in the order a.dng,b.dng)",
                "the exposure time of a.dng, b.dng (--exposures-s in seconds, one per file in the order a.dng,b.dng)",
                "the ISO of a.dng, b.dng (--iso, one for all files)", "the focal length (--focal-length-mm, or --rig",
                "the focus distance (--focus-m, or --rig rig.toml)"):  # fmt: skip
        assert ask in err, ask  # every missing value in one message
    err = one_line_error(agent("import", str(tmp_path), "-o", str(tmp_path / "s"), *LENS, "--f-numbers", "22,8"))
    assert "f-number" not in err and "exposure time of a.dng, b.dng (--exposures-s" in err and "--iso" in err
    err = one_line_error(agent("import", str(tmp_path), "-o", str(tmp_path / "s"), "--f-numbers", "22,8,4"))
    assert "--f-numbers needs one value per file, 2 in this order: a.dng, b.dng; got 3" in err
    exposure = ["--f-numbers", "22,8", "--exposures-s", "0.25,0.0333", "--iso", "200"]
    err = one_line_error(agent("import", str(tmp_path), "-o", str(tmp_path / "s"), *exposure, "--focus-m", "1"))
    assert "the focal length (--focal-length-mm, or --rig rig.toml)" in err
    assert agent("import", str(tmp_path), "-o", str(tmp_path / "s"), *exposure, *LENS).returncode == 0
    frames = read_scene(tmp_path / "s").info.extra["capture"]["frames"]
    assert frames[0]["exposure_sources"] == {"f_number": "the command line", "exposure_s": "the command line",
                                             "iso": "the command line"}  # fmt: skip
    assert frames[1]["given_on_command_line"] == {"f_number": 8.0, "exposure_s": 0.0333, "iso": 200.0}


def test_brackets_that_are_not_one_bracket_are_refused(tmp_path, canon_bracket):
    same = tmp_path / "IMG_0003.dng"
    same.write_bytes(with_exif(canon_bytes(), f_number=8, exposure_s=1 / 60, iso=100))
    err = one_line_error(agent("import", str(canon_bracket[1]), str(same), "-o", str(tmp_path / "s"), *LENS))
    assert "were both taken at f/8: import one file per aperture" in err
    iso = tmp_path / "IMG_0004.dng"
    iso.write_bytes(with_exif(canon_bytes(), f_number=4, exposure_s=1 / 60, iso=400))
    err = one_line_error(agent("import", str(canon_bracket[0]), str(iso), "-o", str(tmp_path / "s"), *LENS))
    assert "ISO 400" in err and "a bracket keeps one ISO" in err
    sim = _simulated_raw(tmp_path / "sim")[1]
    err = one_line_error(agent("import", str(canon_bracket[0]), str(sim), "-o", str(tmp_path / "s"), *LENS))
    assert f"taken with defocus-rig Simulated DSLR, but {canon_bracket[0]} with Canon EOS Kiss X4" in err
    assert not (tmp_path / "s").exists() and not (tmp_path / ".s.importing").exists()


@pytest.mark.parametrize("damage", ["cut at 50 %", "header without pixels", "pixels zeroed"])
def test_a_damaged_file_in_the_bracket_is_named_and_nothing_is_left(tmp_path, canon_bracket, damage):
    canon_bracket[1].write_bytes(damaged_copies(canon_bracket[1].read_bytes())[damage])
    err = one_line_error(agent("import", *map(str, canon_bracket), "-o", str(tmp_path / "s"), *LENS))
    assert f"capture-agent import: {canon_bracket[1]}: " in err
    assert ("truncated:" in err) == (damage != "pixels zeroed")
    assert not (tmp_path / "s").exists() and not (tmp_path / ".s.importing").exists()


def _simulated_raw(folder: Path) -> list[Path]:
    assert agent("simulate", "-o", str(folder), "--resolution", "96x72", "--f-numbers", "22,8,4").returncode == 0
    return sorted((folder / "raw").glob("*.dng"))


def test_the_simulators_raw_files_import_to_the_same_scene(tmp_path):
    captured = tmp_path / "captured"
    _simulated_raw(captured)
    original = read_scene(captured)
    pitch_um = original.info.extra["capture"]["sensor_pixel_pitch_m"] * 1e6
    result = agent("import", str(captured / "raw"), "--spool", str(tmp_path / "spool"), "--name", "again",
                   "--pixel-pitch-um", f"{pitch_um!r}")  # fmt: skip
    assert result.returncode == 0, result.stderr
    (imported_dir,) = (tmp_path / "spool" / "pending").iterdir()
    imported = read_scene(imported_dir)
    assert imported_dir.name.startswith("again-")
    assert [f.f_number for f in imported.info.frames] == [22.0, 8.0, 4.0]
    assert imported.info.lens == original.info.lens  # focal length and focus from the simulator's EXIF
    for a, b in zip(original.info.frames, imported.info.frames, strict=True):
        np.testing.assert_array_equal(original.image(a), imported.image(b))
        assert (a.exposure_s, a.energy_factor) == (b.exposure_s, b.energy_factor)


def test_depth_maps_are_checked_for_metres(tmp_path, canon_bracket):
    depth = np.full((578, 867), 1500.0, np.float32)  # millimetres
    np.save(tmp_path / "depth_mm.npy", depth)
    flags = ["--depth-intrinsics", "700,700,433,289", "--depth-in-dslr-view"]
    err = one_line_error(agent("import", *map(str, canon_bracket), "-o", str(tmp_path / "s"), *LENS,
                               "--depth", str(tmp_path / "depth_mm.npy"), *flags))  # fmt: skip
    assert "median depth 1500 is not plausible in metres (millimetres?)" in err
    np.save(tmp_path / "depth.npy", depth / 1000)
    result = agent("import", *map(str, canon_bracket), "-o", str(tmp_path / "s"), *LENS,
                   "--depth", str(tmp_path / "depth.npy"), *flags)  # fmt: skip
    assert result.returncode == 0, result.stderr
    scene = read_scene(tmp_path / "s")
    assert scene.info.realsense.view == "aif" and scene.info.realsense.intrinsics["fx"] == 700
    np.testing.assert_allclose(scene.realsense_depth_m, 1.5)
    assert reference_name(scene.info) == "depth map depth.npy"  # what the scores and the report call it


def test_srgb_pairs_are_linearised_and_marked_approximate(tmp_path):
    rng = np.random.default_rng(0)
    base = rng.integers(20, 200, (40, 60, 3)).astype(np.uint8)
    Image.fromarray(base).save(tmp_path / "f22.png")
    Image.fromarray(base).save(tmp_path / "f8.png")
    flags = ["--srgb", "--f-numbers", "22,8", "--exposures-s", "0.25,0.25", "--iso", "100", *LENS]
    result = agent("import", str(tmp_path / "f22.png"), str(tmp_path / "f8.png"), "-o", str(tmp_path / "s"), *flags)
    assert result.returncode == 0, result.stderr
    assert "approximate" in result.stderr
    scene = read_scene(tmp_path / "s")
    assert scene.info.extra["capture"]["radiometry"] == "srgb-approximate"
    v = base / 255.0
    linear = np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)
    np.testing.assert_allclose(scene.aif_image, linear, rtol=1e-5)
    np.testing.assert_allclose(scene.image(scene.info.blurred[0]), linear * 64 / 484, rtol=1e-5)
    rgba = np.dstack([base, np.full(base.shape[:2], 255, np.uint8)])
    rgba[:10, :, 3] = 0
    Image.fromarray(rgba).save(tmp_path / "f8.png")
    err = one_line_error(agent("import", str(tmp_path / "f22.png"), str(tmp_path / "f8.png"), "-o",
                               str(tmp_path / "t"), *flags))  # fmt: skip
    assert "25.0 % of its pixels are transparent" in err
    Image.fromarray(base).save(tmp_path / "f8.png")
    refusals = [
        (["--f-numbers", "0.1,900"], "--f-numbers: f/0.1 is outside the plausible f/0.5 to f/256"),
        (["--exposures-s", "1e9,0.25"], "--exposures-s: 1e+09 s is outside the plausible 1e-06 s"),
        (["--iso", "1e8"], "--iso: ISO 1e+08 is outside the plausible ISO 1 to"),
        (["--focus-m", "1e6"], "--focus-m: 1e+06 m is outside the plausible 0.01 m to 100000 m"),
        (["--focal-length-mm", "0.01"], "--focal-length-mm: 0.01 mm is outside the plausible"),
    ]
    for given, said in refusals:
        err = one_line_error(agent("import", str(tmp_path / "f22.png"), str(tmp_path / "f8.png"), "-o",
                                   str(tmp_path / "u"), *flags, *given))  # fmt: skip
        assert said in err and not (tmp_path / "u").exists(), err


def test_paths_that_are_not_there_are_named(tmp_path, canon_bracket):
    err = one_line_error(agent("import", str(canon_bracket[0]), str(tmp_path / "nope.CR2"), "-o", str(tmp_path / "s")))
    assert f"{tmp_path / 'nope.CR2'}: no such file or folder" in err
    (tmp_path / "taken").mkdir()
    err = one_line_error(agent("import", *map(str, canon_bracket), "-o", str(tmp_path / "taken"), *LENS))
    assert "already exists; -o names a new scene folder" in err
    err = one_line_error(agent("import", str(tmp_path / "taken"), "-o", str(tmp_path / "s")))
    assert "holds no RAW files" in err


def test_a_realsense_recording_is_averaged_like_a_live_capture(tmp_path, canon_bracket):
    from tests.agent.test_realsense import H, SoftwareRealSense, W

    recording = tmp_path / "desk.db3"
    SoftwareRealSense().record(recording, [np.full((H, W), 1000 + 10 * k, np.uint16) for k in range(8)])
    result = agent("import", *map(str, canon_bracket), "-o", str(tmp_path / "s"), *LENS, "--depth", str(recording))
    assert result.returncode == 0, result.stderr
    assert "the depth is in the RealSense's own view and the command line names no calibration" in result.stderr
    scene = read_scene(tmp_path / "s")
    assert scene.info.realsense.view == "realsense" and scene.info.realsense.intrinsics["fx"] == pytest.approx(50.0)
    assert scene.info.realsense.distortion["model"] == "brown_conrady"  # the recording's, in the validated section
    np.testing.assert_allclose(scene.realsense_depth_m, 1.035, rtol=1e-5)  # the mean of 1000, 1010, … 1070 mm
    meta = scene.info.extra["capture"]["realsense"]
    assert meta["frames_averaged"] == 8 and meta["device"].startswith("Intel RealSense D435 (software)")
    (tmp_path / "not.db3").write_bytes(b"not a recording")
    err = one_line_error(agent("import", *map(str, canon_bracket), "-o", str(tmp_path / "t"), *LENS, "--depth",
                               str(tmp_path / "not.db3")))  # fmt: skip
    assert "not.db3: not a RealSense recording this SDK can play" in err


def test_imports_racing_for_one_name_publish_exactly_one_complete_scene(tmp_path, canon_bracket):
    out = tmp_path / "desk"
    mine = tmp_path / ".desk.importing"  # a folder of the user's own that an older staging name would have hit
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    command = [sys.executable, "-m", "capture_agent.cli", "import", *map(str, canon_bracket), "-o", str(out), *LENS]
    racers = [subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
              for _ in range(4)]  # fmt: skip
    outcomes = [(racer.wait(timeout=300), racer.stderr.read()) for racer in racers]
    assert sorted(code for code, _ in outcomes) == [0, 2, 2, 2], outcomes
    for code, err in outcomes:
        if code:
            assert err.count("\n") == 1 and f"capture-agent import: {out}: " in err and "exists" in err, err
    scene = read_scene(out)  # complete and readable
    assert [f.f_number for f in scene.info.frames] == [22.0, 8.0] and len(list((out / "raw").iterdir())) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == [".desk.importing", "IMG_0001.dng", "IMG_0002.dng", "desk"]
    assert (mine / "notes.txt").read_text() == "keep"  # nothing outside the destination touched


def test_an_output_that_is_a_symlink_is_refused_and_a_hostile_file_name_never_reaches_a_stored_name(
    tmp_path, canon_bracket
):
    link = tmp_path / "s"
    link.symlink_to(tmp_path / "nowhere")
    err = one_line_error(agent("import", *map(str, canon_bracket), "-o", str(link), *LENS))
    assert f"{link}: a symlink; -o names a new scene folder" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["IMG_0001.dng", "IMG_0002.dng", "s"]
    hostile = tmp_path / "IMG_0003.dng\nINJECT \x1b[31m"
    canon_bracket[1].rename(hostile)
    result = agent("import", str(canon_bracket[0]), str(hostile), "-o", str(tmp_path / "t"), *LENS)
    assert result.returncode == 0, result.stderr
    assert sorted(p.name for p in (tmp_path / "t" / "raw").iterdir()) == ["01_f22.dng", "02_f8.bin"]
    assert "\x1b" not in result.stderr and "INJECT" not in result.stderr.replace("\\nINJECT", "")
    hostile.write_bytes(b"not a raw file")
    err = one_line_error(agent("import", str(canon_bracket[0]), str(hostile), "-o", str(tmp_path / "u"), *LENS))
    assert "IMG_0003.dng\\nINJECT \\x1b[31m: not a RAW file LibRaw can read" in err


def test_a_focus_stepped_frame_imports_as_the_simulator_captured_it(tmp_path):
    captured = tmp_path / "captured"
    assert agent("simulate", "-o", str(captured), "--resolution", "96x72", "--f-numbers", "22,8,4",
                 "--focus-step", "near:2").returncode == 0  # fmt: skip
    original = read_scene(captured)
    (step_file,) = (captured / "raw").glob("*_focus-near.dng")
    pitch_um = f"{original.info.extra['capture']['sensor_pixel_pitch_m'] * 1e6!r}"
    # a folder's files: the stepped one is taken out of the bracket, whatever its name
    out = tmp_path / "imported"
    result = agent("import", str(captured / "raw"), "--focus-step-frame", "near", str(step_file), "-o", str(out),
                   "--pixel-pitch-um", pitch_um)  # fmt: skip
    assert result.returncode == 0, result.stderr
    line = result.stdout.splitlines()[1]
    assert line.startswith(f"focus-stepped frame (focus driven near, f/4): raw/04_f4_focus-near.dng ← {step_file}")
    hint = original.info.extra["capture"]["frames"][3]["exif"]["focus_distance_m"]
    assert f"its EXIF records focus at {hint:.3g} m" in line
    imported = read_scene(out)
    assert [(f.role, f.f_number, f.focus_step) for f in imported.info.frames] == [
        ("aif", 22.0, None), ("blurred", 8.0, None), ("blurred", 4.0, None), ("focus_step", 4.0, "near")]  # fmt: skip
    assert imported.info.lens == original.info.lens  # the bracket's focus, not the stepped frame's
    for a, b in zip(original.info.frames, imported.info.frames, strict=True):
        np.testing.assert_array_equal(original.image(a), imported.image(b))
        assert a.energy_factor == b.energy_factor
    manifest = json.loads(agent("import", *(str(p) for p in sorted((captured / "raw").glob("0[123]_*.dng"))),
                                "--focus-step-frame", "near", str(step_file), "-o", str(tmp_path / "again"),
                                "--pixel-pitch-um", pitch_um, "--json").stdout)["frames"]  # fmt: skip
    assert [(f["role"], f["source_file"]) for f in manifest][-1] == ("focus_step", str(step_file))
    assert manifest[-1]["exif_focus_distance_m"] == pytest.approx(hint)


def test_a_focus_stepped_frame_that_is_not_one_is_refused(tmp_path, canon_bracket):
    step = tmp_path / "step.dng"
    step.write_bytes(with_exif(canon_bytes(), f_number=5.6, exposure_s=1 / 60, iso=100))
    bracket = [str(p) for p in canon_bracket]
    err = one_line_error(agent("import", *bracket, "--focus-step-frame", "near", str(step), "-o",
                               str(tmp_path / "s"), *LENS))  # fmt: skip
    assert (f"{step}: the focus-stepped frame was taken at f/5.6; it must be taken at one of the bracket's blurred "
            "apertures (f/8)") in err  # fmt: skip
    err = one_line_error(agent("import", *bracket, "--focus-step-frame", "sideways", str(step), "-o",
                               str(tmp_path / "s"), *LENS))  # fmt: skip
    assert "--focus-step-frame: the direction must be one of near, far, got 'sideways'" in err
    err = one_line_error(agent("import", *bracket, "--focus-step-frame", "far", bracket[1], "-o",
                               str(tmp_path / "s"), *LENS))  # fmt: skip
    assert "is the --focus-step-frame; name it there only, not among the bracket" in err
    err = one_line_error(agent("import", *bracket, "--focus-step-frame", "far", str(tmp_path / "none.dng"), "-o",
                               str(tmp_path / "s"), *LENS))  # fmt: skip
    assert "none.dng: no such file" in err
    assert not (tmp_path / "s").exists()
