"""rig.toml parsing and the bracket plan: snapping, order, and what gets recorded."""

import dataclasses
import json
import math

import numpy as np
import pytest

from capture_agent.bracket import plan_bracket
from capture_agent.camera.base import CameraError, Choices, Exposure
from capture_agent.camera.values import nearest, parse_f_number, parse_iso, parse_shutter_s
from capture_agent.capture import capture_into
from capture_agent.realsense import Intrinsics
from capture_agent.rig import RigFileError, parse_rig, read_rig
from capture_agent.sim.camera import EXPOSURES_S, F_NUMBERS, ISOS
from capture_agent.sim.realsense import RealSensePose
from capture_agent.sim.rig import simulated_rig_for_scene
from defocus_common.camera import PinholeCamera
from defocus_common.scene import read_scene
from tests.support.agent_helpers import BRACKET, flat_scene

RIG = """
[lens]
focal_length_mm = 50
focus_distance_m = 0.8
[sensor]
pixel_pitch_um = 6.41
[bracket]
iso = 100
f_numbers = [22, 8, 4]
base_exposure_s = 0.25
working_resolution = [1126, 750]
[realsense]
frames = 30
filters = ["spatial"]
[calibration]
file = "rig.json"
[spool]
dir = "/var/spool/defocus"
[server]
target = "gpu-host:50051"
"""


def test_rig_file_round_trip(tmp_path):
    path = tmp_path / "rig.toml"
    path.write_text(RIG)
    rig = read_rig(path)
    assert (rig.lens.focal_length_m, rig.lens.focus_distance_m, rig.lens.pixel_pitch_m) == pytest.approx(
        (0.05, 0.8, 6.41e-6)
    )
    assert rig.bracket.f_numbers == (22.0, 8.0, 4.0) and rig.bracket.base_f_number == 22.0
    assert rig.bracket.working_resolution == (1126, 750)
    assert rig.realsense_enabled and rig.realsense_frames == 30 and rig.realsense_filters == ("spatial",)
    assert rig.calibration_file == tmp_path / "rig.json" and str(rig.spool_dir) == "/var/spool/defocus"
    with pytest.raises(RigFileError, match="calibration.file: calibration file .* does not exist"):
        rig.calibration()
    (tmp_path / "rig.json").write_text('{"version": 1}')
    with pytest.raises(RigFileError, match="calibration.file: calibration file .*rig.json: dslr is missing"):
        rig.calibration()  # a broken calibration is refused before anything is captured with it
    doc = RealSensePose.mounted(
        (0.03, -0.07, 0.0), (0.0, 0.0, 0.0), Intrinsics(64, 48, 50, 50, 31.5, 23.5)
    ).calibration(PinholeCamera(np.diag([100.0, 100.0, 1.0]), np.zeros(5), (128, 96)))
    (tmp_path / "rig.json").write_text(json.dumps(doc))
    assert rig.calibration().doc == doc


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (("focal_length_mm = 50", ""), "lens.focal_length_mm is missing"),
        (("focus_distance_m = 0.8", "focus_distance_m = 0.04"), "must exceed the focal length"),
        (("f_numbers = [22, 8, 4]", "f_numbers = [22]"), "at least two"),
        (("f_numbers = [22, 8, 4]", "f_numbers = [22, 8, 8]"), "distinct"),
        (("f_numbers = [22, 8, 4]", 'f_numbers = [22, "f/8"]'), r"f_numbers\[1\]"),
        (("iso = 100", "iso = -1"), "bracket.iso must be a number"),
        (("working_resolution = [1126, 750]", "working_resolution = [1126]"), "working_resolution"),
        (('filters = ["spatial"]', 'filters = ["magic"]'), "realsense.filters"),
        (("frames = 30", "frames = 0"), "realsense.frames"),
        (('target = "gpu-host:50051"', 'target = "gpu-host"'), "HOST:PORT"),
        (("[spool]", "[spoool]"), "unknown table"),
        (("[lens]", "[lens"), "not valid TOML"),
    ],
)
def test_rig_file_errors_name_the_key(tmp_path, edit, message):
    path = tmp_path / "rig.toml"
    path.write_text(RIG.replace(*edit))
    with pytest.raises(RigFileError, match=message):
        read_rig(path)


def test_missing_rig_file():
    with pytest.raises(RigFileError, match="does not exist"):
        read_rig("/nonexistent/rig.toml")
    with pytest.raises(RigFileError, match="sensor.pixel_pitch_um"):
        parse_rig({"lens": {"focal_length_mm": 50, "focus_distance_m": 1}}, __import__("pathlib").Path("rig.toml"))


@pytest.mark.parametrize(
    ("text", "value"),
    [("f/8", 8.0), ("F5.6", 5.6), ("11", 11.0), ("implicit auto", None), ("", None)],
)
def test_parse_f_number(text, value):
    assert parse_f_number(text) == value


@pytest.mark.parametrize(
    ("text", "value"),
    [("1/125", 0.008), ("0.0100s", 0.01), ("2.5", 2.5), ('30"', 30.0), ('1"3', 1.3), ("bulb", None), ("1/0", None)],
)
def test_parse_shutter(text, value):
    assert parse_shutter_s(text) == (pytest.approx(value) if value else None)


def test_parse_iso_and_nearest():
    assert parse_iso("ISO 400") == 400.0 and parse_iso("Auto") is None
    assert nearest(0.033, EXPOSURES_S) == pytest.approx(1 / 30)
    assert nearest(2.0, (1.0, 4.0)) == 4.0  # a tie in stops goes to the longer exposure


def test_plan_keeps_exposure_constant_and_snaps():
    choices = Choices(F_NUMBERS, EXPOSURES_S, ISOS)
    plan = plan_bracket(BRACKET.__class__(100.0, (8.0, 4.0, 22.0, 11.0), 22.0, 0.25, None), choices)
    assert [f.f_number for f in plan] == [22.0, 11.0, 8.0, 4.0] and plan[0].role == "aif"
    assert all(f.role == "blurred" for f in plan[1:])
    for frame in plan:
        assert frame.ideal_exposure_s == pytest.approx(0.25 * (frame.f_number / 22.0) ** 2)
        assert frame.exposure_s in EXPOSURES_S
        best = min(abs(math.log(t / frame.ideal_exposure_s)) for t in EXPOSURES_S)
        assert abs(math.log(frame.exposure_s / frame.ideal_exposure_s)) == pytest.approx(best)
    assert [f.exposure_s for f in plan] == pytest.approx([0.25, 1 / 15, 1 / 30, 1 / 125])


def test_plan_refuses_what_the_body_does_not_offer():
    choices = Choices(F_NUMBERS, EXPOSURES_S, ISOS)
    with pytest.raises(CameraError, match=r"f-number 7 \(nearest: 7.1"):
        plan_bracket(BRACKET.__class__(100.0, (22.0, 7.0), 22.0, 0.25, None), choices)
    with pytest.raises(CameraError, match="ISO 150"):
        plan_bracket(BRACKET.__class__(150.0, (22.0, 8.0), 22.0, 0.25, None), choices)
    with pytest.raises(CameraError, match="mode dial"):
        plan_bracket(BRACKET, Choices((), EXPOSURES_S, ISOS))


def test_recorded_values_are_the_files_not_the_plan(tmp_path):
    """A body that quietly takes another shutter speed than asked: EXIF wins, and a warning says so."""
    camera, depth, settings = simulated_rig_for_scene(flat_scene(), 0.05, 0.8, BRACKET)

    class Sloppy(type(camera)):
        def dng(self, exposure):
            return super().dng(Exposure(exposure.f_number, 1 / 25 if exposure.f_number == 8 else exposure.exposure_s))

    camera.__class__ = Sloppy
    report = capture_into(tmp_path / "s", camera, depth, settings, "sloppy", "sloppy-1")
    scene = read_scene(tmp_path / "s")
    blurred = scene.info.blurred[0]
    assert blurred.exposure_s == pytest.approx(1 / 25)
    assert blurred.energy_factor == pytest.approx((0.25 / (1 / 25)) * 64 / 484)
    assert any("the camera disagrees with the file: exposure time 0.04 (file) vs 0.03333" in w for w in report.warnings)
    record = scene.info.extra["capture"]["frames"][1]
    assert record["planned"]["exposure_s"] == pytest.approx(1 / 30) and record["exif"]["exposure_s"] == 0.04
    a, b = scene.image(scene.info.aif)[4:-4, 4:-4], scene.image(blurred)[4:-4, 4:-4]
    np.testing.assert_allclose(b.mean(axis=(0, 1)), a.mean(axis=(0, 1)), rtol=0.01)


def test_focus_distance_from_exif_else_the_rig(tmp_path):
    camera, _, settings = simulated_rig_for_scene(flat_scene(), 0.05, 0.8, BRACKET, report_focus=False)
    capture_into(tmp_path / "a", camera, None, settings, "a", "a")
    scene = read_scene(tmp_path / "a")
    assert scene.info.lens.focus_distance_m == 0.8
    assert scene.info.extra["capture"]["focus_distance_source"] == "rig.toml"
    camera, _, settings = simulated_rig_for_scene(flat_scene(), 0.05, 1.2, BRACKET)
    settings = dataclasses.replace(settings, lens=dataclasses.replace(settings.lens, focus_distance_m=0.8))
    report = capture_into(tmp_path / "b", camera, None, settings, "b", "b")
    scene = read_scene(tmp_path / "b")
    assert scene.info.lens.focus_distance_m == 1.2 and scene.info.extra["capture"]["focus_distance_source"] == "exif"
    assert any("the files record focus distance 1.2 m, rig.toml says 0.8 m" in w for w in report.warnings)


def test_saturated_and_underexposed_frames_are_flagged(tmp_path):
    camera, _, settings = simulated_rig_for_scene(
        flat_scene(level=1.0), 0.05, 0.8, BRACKET.__class__(100.0, (22.0, 8.0), 22.0, 2.0, None)
    )
    report = capture_into(tmp_path / "hot", camera, None, settings, "hot", "hot")
    flags = [f["flags"] for f in read_scene(tmp_path / "hot").info.extra["capture"]["frames"]]
    assert flags == [["saturated"], ["saturated"]] and sum("saturated" in w for w in report.warnings) == 2
    camera, _, settings = simulated_rig_for_scene(
        flat_scene(level=0.05), 0.05, 0.8, BRACKET.__class__(100.0, (22.0, 8.0), 22.0, 1 / 15, None)
    )
    report = capture_into(tmp_path / "dark", camera, None, settings, "dark", "dark")
    flags = [f["flags"] for f in read_scene(tmp_path / "dark").info.extra["capture"]["frames"]]
    assert flags == [["underexposed"], ["underexposed"]] and any("lengthen" in w for w in report.warnings)


def test_the_readme_shows_the_rig_file_init_rig_writes(tmp_path):
    import re
    from pathlib import Path

    from capture_agent.rig import EXAMPLE_RIG_TOML, parse_rig
    from defocus_common.documents import parse_toml

    readme = (Path(__file__).parents[2] / "README.md").read_text()
    blocks = re.findall(r"```toml\n(.*?)```", readme, re.S)
    assert EXAMPLE_RIG_TOML in blocks
    rig = parse_rig(parse_toml(EXAMPLE_RIG_TOML, "the example"), tmp_path / "rig.toml")
    assert rig.server_target == "127.0.0.1:50051" and rig.calibration() is None and rig.token_file is None
