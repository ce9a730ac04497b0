"""The libgphoto2 backend against libgphoto2's own virtual USB camera (vusb; VCAMERADIR set in conftest).

The virtual camera serves the ``.jpg`` files of VCAMERADIR; the tests put the simulator's DNG of the
aperture currently set on the virtual body there just before each capture, so a whole bracket runs
through libgphoto2's real PTP code.
"""

import json
import os
from pathlib import Path

import numpy as np
import pytest

gp = pytest.importorskip("gphoto2")

from capture_agent.camera.base import CameraError, Exposure  # noqa: E402
from capture_agent.camera.gphoto import GPhotoCamera, explain  # noqa: E402
from capture_agent.camera.values import parse_f_number, parse_shutter_s  # noqa: E402
from capture_agent.capture import capture_into  # noqa: E402
from capture_agent.sim.rig import simulated_rig_for_scene  # noqa: E402
from defocus_common.scene import read_scene  # noqa: E402
from tests.support.agent_helpers import BRACKET, flat_scene  # noqa: E402

SERVED = Path(os.environ["VCAMERADIR"]) / "capture.jpg"


@pytest.fixture(scope="module")
def sim():
    # one geometry for the whole module: the virtual camera reads each file's size once
    camera, depth, settings = simulated_rig_for_scene(flat_scene(32, 48), 0.05, 0.8, BRACKET)
    SERVED.write_bytes(camera.dng(Exposure(22.0, 0.1, 100.0)))
    return camera, depth, settings


class FeedingCamera:
    """A ``gphoto2.Camera`` whose capture first renders what the virtual body is set to, and can fail."""

    def __init__(self, sim_camera, failures=()):
        self._camera = gp.Camera()
        self._camera.init()
        self._sim = sim_camera
        self.failures = list(failures)
        self.captures = 0

    def __getattr__(self, name):
        return getattr(self._camera, name)

    def capture(self, kind):
        if self.failures:
            raise gp.GPhoto2Error(self.failures.pop(0))
        config = self._camera.get_config()
        n = parse_f_number(config.get_child_by_name("f-number").get_value())
        t = parse_shutter_s(config.get_child_by_name("shutterspeed").get_value())
        SERVED.write_bytes(self._sim.dng(Exposure(n, t, 100.0)))
        self.captures += 1
        return self._camera.capture(kind)


def test_widgets_choices_and_settings(sim):
    camera = GPhotoCamera()
    try:
        choices = camera.choices()
        assert 22.0 in choices.f_numbers and 8.0 in choices.f_numbers
        assert 0.01 in choices.exposures_s and choices.isos == ()  # the virtual body has no ISO control
        reported = camera.set_exposure(Exposure(11.0, 0.02))
        assert reported == Exposure(11.0, 0.02, None)
        assert camera.settings()["f-number"] == "f/11"
        with pytest.raises(CameraError, match="does not offer"):
            camera.set_exposure(Exposure(12.5, 0.02))
        shot = camera.capture()
        assert shot.data == SERVED.read_bytes() and shot.reported.f_number == 11.0
    finally:
        camera.close()


def test_busy_is_retried_and_other_errors_are_not(sim):
    sim_camera = sim[0]
    feeding = FeedingCamera(sim_camera, failures=[-110, -110])
    camera = GPhotoCamera(feeding, backoff_s=0.01)
    shot = camera.capture()
    assert feeding.captures == 1 and camera.retried == ["camera busy (-110)", "camera busy (-110)"]
    assert shot.data[:4] == b"II*\x00"
    feeding.failures = [-110] * 10
    with pytest.raises(CameraError, match="busy"):
        GPhotoCamera(feeding, retries=2, backoff_s=0.001).capture()
    feeding.failures = [-1]
    with pytest.raises(CameraError, match="Unspecified"):
        GPhotoCamera(feeding, backoff_s=0.001).capture()
    camera.close()


def test_errors_a_person_can_act_on():
    assert "no camera found" in str(explain(gp.GPhoto2Error(gp.GP_ERROR_MODEL_NOT_FOUND)))
    claim = str(explain(gp.GPhoto2Error(gp.GP_ERROR_IO_USB_CLAIM)))
    assert "could not claim" in claim and "automounter" in claim and "gvfs" in claim


def test_a_whole_bracket_through_the_virtual_camera(sim, tmp_path):
    sim_camera, depth, settings = sim
    feeding = FeedingCamera(sim_camera, failures=[-110])
    camera = GPhotoCamera(feeding, backoff_s=0.01)
    report = capture_into(tmp_path / "scene", camera, depth, settings, "vcam", "vcam-1")
    camera.close()
    scene = read_scene(tmp_path / "scene")
    aif, blurred = scene.info.aif, scene.info.blurred[0]
    # the virtual body offers 1, 0.1, 0.05, … s: 0.25 s at f/22 snaps to 0.1 s, 1/30 s at f/8 to 0.05 s
    assert (aif.f_number, aif.exposure_s, blurred.f_number, blurred.exposure_s) == (22.0, 0.1, 8.0, 0.05)
    assert any("the body has no" in w for w in report.warnings)
    # energy balance from the EXIF values: the flat grey matches away from the borders
    a, b = scene.image(aif)[4:-4, 4:-4], scene.image(blurred)[4:-4, 4:-4]
    np.testing.assert_allclose(b.mean(axis=(0, 1)), a.mean(axis=(0, 1)), rtol=0.01)
    record = scene.info.extra["capture"]["frames"][1]
    assert record["planned"]["exposure_s"] == 0.05 and record["planned"]["ideal_exposure_s"] == pytest.approx(
        0.25 * 64 / 484
    )
    assert record["reported_by_camera"] == {"f_number": 8.0, "exposure_s": 0.05, "iso": None}
    assert (tmp_path / "scene" / "raw" / "02_f8.jpg").read_bytes()[:4] == b"II*\x00"


def test_check_camera_and_status_see_the_virtual_body(sim, capsys):
    from capture_agent.cli import main

    assert main(["check-camera", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert 8.0 in doc["choices"]["f_numbers"] and doc["choices"]["isos"] == []
    assert "shutterspeed" in doc["settings"] and doc["camera"].endswith("on usb:001,001")
    assert main(["check-camera"]) == 0
    out = capsys.readouterr().out
    assert "isos: (no control)" in out and "f-number = " in out
    assert main(["status"]) == 0
    assert "camera: " in capsys.readouterr().out
