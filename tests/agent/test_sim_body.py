"""The simulated body's impairments against independent references: stop arithmetic, the EXIF a real body writes,
the light each shot gets, the vignetting's corners, and the motion's exact resampling."""

import io
import math

import exifread
import numpy as np
import pytest
import tifffile

from capture_agent.camera.base import Exposure
from capture_agent.sim.body import (
    BodyModel,
    corner_illumination,
    real_exposure_s,
    real_f_number,
    relative_illumination,
)
from capture_agent.sim.camera import SimulatedCamera
from capture_agent.sim.sensor import SensorModel
from defocus_common.errors import InputError
from defocus_common.resample import Similarity, sample
from tests.support.agent_helpers import flat_scene, textured_scene

QUIET = SensorModel(read_noise_e=0.0, photons_per_unit=8.6e9, gain_dn_per_e_iso100=0.0025)  # ~1e-4 noise, no clip


@pytest.mark.parametrize(
    ("marked", "real"), [(22.0, 2**4.5), (11.0, 2**3.5), (5.6, 2**2.5), (8.0, 8.0), (4.0, 4.0), (1.4, 2**0.5)]
)
def test_a_marked_f_number_is_the_nearest_sixth_stop(marked, real):
    assert real_f_number(marked) == pytest.approx(real, rel=1e-12)


@pytest.mark.parametrize(
    ("marked", "real"), [(1 / 30, 1 / 32), (1 / 60, 1 / 64), (1 / 15, 1 / 16), (1 / 6, 2 ** (-8 / 3)), (0.25, 0.25)]
)
def test_a_marked_exposure_time_is_the_nearest_third_stop(marked, real):
    assert real_exposure_s(marked) == pytest.approx(real, rel=1e-12)


def test_the_bodys_settings_are_checked_by_name():
    with pytest.raises(InputError, match=r"body.motion_px must be a number in \[0, 20\] px, got -1"):
        BodyModel(motion_px=-1)
    with pytest.raises(InputError, match="body.real_stops must be true or false"):
        BodyModel(real_stops=1)
    assert BodyModel.ideal().is_ideal and not BodyModel.dslr().is_ideal


def _pixels(dng: bytes) -> np.ndarray:
    return tifffile.imread(io.BytesIO(dng)).astype(np.float64)


def test_an_ideal_body_writes_the_pixels_it_always_did_and_draws_nothing_more():
    scene = flat_scene(16, 24)
    plain = SimulatedCamera(scene, 0.05, 0.8, seed=3)
    ideal = SimulatedCamera(scene, 0.05, 0.8, seed=3, body=BodyModel.ideal())
    for n in (22.0, 8.0):
        exposure = Exposure(n, 1 / 30, 100.0)
        np.testing.assert_array_equal(_pixels(plain.dng(exposure)), _pixels(ideal.dng(exposure)))
    assert ideal.truths == []


def test_real_stops_expose_at_the_real_stop_and_exif_carries_both():
    scene, exposure = flat_scene(16, 24, level=0.3), Exposure(22.0, 1 / 30, 100.0)
    black = SensorModel().black_level
    ideal = SimulatedCamera(scene, 0.05, 0.8, sensor=QUIET)
    real = SimulatedCamera(scene, 0.05, 0.8, sensor=QUIET, body=BodyModel(real_stops=True))
    real.set_exposure(exposure)
    shot = real.capture()
    ratio = (_pixels(shot.data)[8:-8, 8:-8] - black).mean() / (_pixels(ideal.dng(exposure))[8:-8, 8:-8] - black).mean()
    expected = (30 / 32) * (22 / 2**4.5) ** 2  # t/N² at the real stop over the marked one
    assert ratio == pytest.approx(expected, rel=2e-3)
    assert real.truths[0].energy_error == pytest.approx(expected, rel=1e-12)
    tags = exifread.process_file(io.BytesIO(shot.data), details=False)
    assert float(tags["Image FNumber"].values[0]) == 22.0  # the marked values
    assert float(tags["Image ExposureTime"].values[0]) == pytest.approx(1 / 30, rel=1e-4)
    assert float(tags["Image ApertureValue"].values[0]) == pytest.approx(9.0, abs=1e-3)  # 2·log2(22.63): APEX
    assert float(tags["Image ShutterSpeedValue"].values[0]) == pytest.approx(5.0, abs=1e-3)  # −log2(1/32)


def test_jitter_and_motion_are_seeded_and_differ_from_shot_to_shot():
    def truths(seed):
        camera = SimulatedCamera(flat_scene(16, 24), 0.05, 0.8, seed=seed, body=BodyModel.dslr())
        for n in (22.0, 8.0, 4.0):
            camera.set_exposure(Exposure(n, 1 / 30, 100.0))
            camera.capture()
        return camera.truths

    first, again, other = truths(0), truths(0), truths(1)
    assert first == again and first != other
    assert len({t.shift_px for t in first}) == 3 and len({t.rotation_deg for t in first}) == 3
    for t in first:
        assert t.f_number == pytest.approx(real_f_number(t.marked_f_number), rel=0.1)
        assert t.exposure_s == pytest.approx(real_exposure_s(t.marked_exposure_s), rel=0.1)


def test_the_vignettings_corners_follow_the_aperture():
    # corners about 0.6 at f/4, 0.8 at f/8, 0.85 from f/11 on (relative to the centre)
    assert corner_illumination(4.0) == pytest.approx(0.60, abs=0.01)
    assert corner_illumination(8.0) == pytest.approx(0.81, abs=0.01)
    assert corner_illumination(real_f_number(11.0)) == corner_illumination(2**4.5) == pytest.approx(0.85, abs=1e-12)
    field = relative_illumination((31, 41), 4.0)
    assert field[15, 20] == pytest.approx(1.0, abs=1e-12)
    assert field[0, 0] == pytest.approx(corner_illumination(4.0), rel=1e-9)
    assert field[15, 0] > field[0, 0] and np.all(np.diff(field[15, 20:]) < 0)  # falls monotonically outward


def _blob(h: int, w: int, x0: float, y0: float, sigma: float = 2.5) -> np.ndarray:
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    return np.exp(-((x - x0) ** 2 + (y - y0) ** 2) / (2 * sigma**2))[..., None]


def _centroid(image: np.ndarray) -> tuple[float, float]:
    y, x = np.mgrid[0 : image.shape[0], 0 : image.shape[1]].astype(np.float64)
    weight = image[..., 0]
    return float((x * weight).sum() / weight.sum()), float((y * weight).sum() / weight.sum())


@pytest.mark.parametrize(("shift", "roll_deg"), [((0.3, -0.7), 0.0), ((0.0, 0.0), 0.2), ((1.6, 0.4), -0.5)])
def test_the_motion_moves_a_blob_where_the_similarity_says(shift, roll_deg):
    h, w, x0, y0 = 64, 96, 70.0, 20.0
    moved = sample(_blob(h, w, x0, y0), Similarity(shift, roll_deg).inverse())  # how the body moves a frame
    cx, cy = (w - 1) / 2, (h - 1) / 2
    theta = math.radians(roll_deg)  # counter-clockwise as seen: with y down, x' = c·x + s·y, y' = −s·x + c·y
    dx, dy = x0 - cx, y0 - cy
    expected = (cx + math.cos(theta) * dx + math.sin(theta) * dy + shift[0],
                cy - math.sin(theta) * dx + math.cos(theta) * dy + shift[1])  # fmt: skip
    assert _centroid(moved) == pytest.approx(expected, abs=0.01)
    assert moved.sum() == pytest.approx(_blob(h, w, x0, y0).sum(), rel=1e-4)  # nothing lost or made


def test_diffraction_blurs_each_frame_by_its_real_stop_and_the_scene_says_whether_it_did(tmp_path):
    from capture_agent.sim.diffraction import diffract
    from capture_agent.sim.optics import render_defocus

    scene = textured_scene(32, 48)
    body = BodyModel(diffraction=True)
    camera = SimulatedCamera(scene, 0.05, 0.8, pixel_pitch_m=12.82e-6, body=body)
    plain = SimulatedCamera(scene, 0.05, 0.8, pixel_pitch_m=12.82e-6)
    assert camera.diffraction and not plain.diffraction and BodyModel.dslr().diffraction
    for n in (22.0, 4.0):
        geometric = render_defocus(scene.radiance, scene.depth_m, plain.lens.with_f_number(n))
        np.testing.assert_array_equal(plain.optical_image(n), geometric)
        np.testing.assert_allclose(camera.optical_image(n), diffract(geometric, n, 12.82e-6), atol=1e-6)

    # f/22's Airy pattern (2.3 px) takes more of each frame's finest detail than f/4's (0.4 px)
    def detail(image: np.ndarray) -> float:
        return float(np.abs(np.diff(image[8:-8, 8:-8], axis=1)).mean())

    kept = {n: detail(camera.optical_image(n)) / detail(plain.optical_image(n)) for n in (22.0, 4.0)}
    assert kept[22.0] < kept[4.0] < 1.0


def test_simulate_with_the_dslr_body_keeps_what_it_did_beside_the_scene(tmp_path, capsys):
    import json

    from capture_agent.cli import main
    from capture_agent.sim.body import BODY_TRUTH_FILE
    from defocus_common.scene import read_scene

    base = ["simulate", "--resolution", "96x72", "--no-realsense"]
    assert main([*base, "--motion-deg", "0", "-o", str(tmp_path / "dslr")]) == 0  # the default body: a DSLR's
    doc = json.loads((tmp_path / "dslr" / BODY_TRUTH_FILE).read_text())
    assert doc["body"] == {**BodyModel.dslr().to_json(), "motion_deg": 0.0}  # one flag changes its one setting
    assert [s["marked_f_number"] for s in doc["shots"]] == [
        f.f_number for f in read_scene(tmp_path / "dslr").info.frames
    ]
    assert all(s["rotation_deg"] == 0.0 and s["shift_px"] != [0.0, 0.0] for s in doc["shots"])
    assert doc["shots"][0]["f_number"] == pytest.approx(2**4.5, rel=0.05)  # the AIF at the real f/22.63, jittered
    assert read_scene(tmp_path / "dslr").info.diffraction is True
    assert main([*base, "--body", "ideal", "-o", str(tmp_path / "ideal")]) == 0
    assert not (tmp_path / "ideal" / BODY_TRUTH_FILE).exists()
    assert read_scene(tmp_path / "ideal").info.diffraction is False  # the solve's --diffraction auto reads this
    assert main([*base, "--body", "ideal", "--diffraction", "on", "-o", str(tmp_path / "diffracting")]) == 0
    assert read_scene(tmp_path / "diffracting").info.diffraction is True
    capsys.readouterr()
    assert main([*base, "--motion-px", "50", "-o", str(tmp_path / "bad")]) == 2
    assert "body.motion_px must be a number in [0, 20] px, got 50.0" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
    assert main([*base, "--aperture-blades", "4", "-o", str(tmp_path / "bad")]) == 2
    assert "body.aperture_blades (0: round) must be an integer in [5, 32], got 4" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
    assert main([*base, "--body", "ideal", "--aperture-blades", "9", "-o", str(tmp_path / "bladed")]) == 0
    assert json.loads((tmp_path / "bladed" / BODY_TRUTH_FILE).read_text())["body"]["aperture_blades"] == 9


def test_the_import_normalises_energy_at_the_real_stop_where_the_files_apex_values_give_it(tmp_path):
    from capture_agent.capture import capture_into
    from capture_agent.rig import BracketConfig
    from capture_agent.sim.rig import simulated_rig_for_scene
    from defocus_common.scene import read_scene

    bracket = BracketConfig(100.0, (22.0, 5.6), 22.0, 0.25, None)  # 1/4 s at f/22 (real 22.63), 1/60 at f/5.6
    means = {}
    for name, body in (("ideal", BodyModel.ideal()), ("real", BodyModel(real_stops=True))):
        camera, _, settings = simulated_rig_for_scene(flat_scene(24, 32), 0.05, 0.8, bracket, realsense=False,
                                                      body=body)  # fmt: skip
        capture_into(tmp_path / name, camera, None, settings, name, name)
        scene = read_scene(tmp_path / name)
        records = scene.info.extra["capture"]["frames"]
        assert [r["energy_stop"]["source"] for r in records] == (["marked"] * 2 if name == "ideal" else ["apex"] * 2)
        means[name] = [scene.image(f)[6:-6, 6:-6].mean() for f in (scene.info.aif, scene.info.blurred[0])]
        if name == "real":
            first, second = (r["energy_stop"] for r in records)
            assert first["f_number"] == pytest.approx(2**4.5, rel=1e-3) and second["f_number"] == pytest.approx(
                2**2.5, rel=1e-3)  # fmt: skip
            assert second["exposure_s"] == pytest.approx(real_exposure_s(records[1]["exif"]["exposure_s"]), rel=1e-3)
            expected = (first["exposure_s"] / second["exposure_s"]) * (second["f_number"] / first["f_number"]) ** 2
            assert scene.info.blurred[0].energy_factor == pytest.approx(expected, rel=1e-9)
            # the lens model reads the real stop; the marked one stays what --blurred names
            assert [f.optics_f_number for f in scene.info.frames] == [first["f_number"], second["f_number"]]
            assert [f.f_number for f in scene.info.frames] == [22.0, 5.6]
        else:
            assert [f.aperture_f_number for f in scene.info.frames] == [None, None]
    for aif, blurred in means.values():  # the frames agree in energy after the normalisation, on either body
        assert blurred == pytest.approx(aif, rel=0.01)


@pytest.mark.parametrize(
    ("exif", "f_number", "exposure_s"),
    [
        ({"f_number": 22.0, "exposure_s": 1 / 30, "aperture_value": 9.0, "shutter_speed_value": 5.0}, 2**4.5, 1 / 32),
        ({"f_number": 2.0, "exposure_s": 2.0, "aperture_value": 2.0, "shutter_speed_value": -1.0}, 2.0, 2.0),
        ({"f_number": 8.0, "exposure_s": 1 / 30, "aperture_value": 7.0, "shutter_speed_value": 3.0}, None, None),
        ({"f_number": 8.0, "exposure_s": 1 / 30}, None, None),
    ],
    ids=["real stops", "a long exposure (Tv < 0)", "a sixth of a stop or more away: not its real stop", "none"],
)
def test_apex_values_give_the_real_stop_only_near_the_marked_one(exif, f_number, exposure_s):
    from capture_agent.exif import read_exif
    from tests.support.agent_helpers import dng_bytes

    read = read_exif(dng_bytes(np.zeros((4, 4), np.uint16), **exif))
    assert read.f_number == exif["f_number"] and read.exposure_s == pytest.approx(exif["exposure_s"], rel=1e-4)
    assert read.apex_f_number == (None if f_number is None else pytest.approx(f_number, rel=1e-3))
    assert read.apex_exposure_s == (None if exposure_s is None else pytest.approx(exposure_s, rel=1e-3))
