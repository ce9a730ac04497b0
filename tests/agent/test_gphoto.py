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


class _Widget:
    """A leaf of a PTP config tree as python-gphoto2 gives it: name, type, value, choices or range."""

    def __init__(self, name, kind, value, choices=(), span=None):
        self.name, self.kind, self.value, self.choices, self.span = name, kind, value, list(choices), span

    def get_name(self):
        return self.name

    def get_type(self):
        return self.kind

    def get_value(self):
        return self.value

    def set_value(self, value):
        self.value = value

    def count_children(self):
        return 0

    def count_choices(self):
        return len(self.choices)

    def get_choice(self, i):
        return self.choices[i]

    def get_range(self):
        return self.span


class _Tree:
    def __init__(self, leaves):
        self.leaves = leaves

    def count_children(self):
        return len(self.leaves)

    def get_child(self, i):
        return self.leaves[i]

    def get_child_by_name(self, name):
        return next(w for w in self.leaves if w.name == name)


class FocusBody:
    """A body's config as libgphoto2 hands it out (a fresh copy per get_config), recording every set_config as the
    values that changed; ``refuse`` makes set_config of the focus drive fail as a lens on MF does."""

    def __init__(self, drive, refuse=False):
        self.values = {"f-number": "f/8", "shutterspeed": "1/60", "viewfinder": 0, "manualfocusdrive": drive[1]}
        self.drive, self.refuse, self.sent = drive, refuse, []

    def get_config(self):
        kind, _, choices, span = self.drive
        return _Tree([_Widget("f-number", gp.GP_WIDGET_RADIO, self.values["f-number"], ["f/8", "f/22"]),
                      _Widget("shutterspeed", gp.GP_WIDGET_RADIO, self.values["shutterspeed"], ["1/60"]),
                      _Widget("viewfinder", gp.GP_WIDGET_TOGGLE, self.values["viewfinder"]),
                      _Widget("manualfocusdrive", kind, self.values["manualfocusdrive"], choices, span)])  # fmt: skip

    def set_config(self, config):
        changed = {w.name: w.value for w in config.leaves if w.value != self.values[w.name]}
        if self.refuse and "manualfocusdrive" in changed:
            raise gp.GPhoto2Error(gp.GP_ERROR)
        self.values.update(changed)
        self.sent.append(changed)


CANON = (gp.GP_WIDGET_RADIO, "None", ["Near 1", "Near 2", "Near 3", "None", "Far 1", "Far 2", "Far 3"], None)
NIKON = (gp.GP_WIDGET_RANGE, 0.0, (), (-32767.0, 32767.0, 1.0))


def test_a_focus_move_sends_the_bodys_command_sequence_in_live_view():
    body = FocusBody(CANON)
    GPhotoCamera(body).drive_focus("near", 2)
    assert body.sent == [{"viewfinder": 1}, {"manualfocusdrive": "Near 2"}, {"manualfocusdrive": "None"},
                         {"viewfinder": 0}]  # fmt: skip
    nikon = FocusBody(NIKON)
    GPhotoCamera(nikon).drive_focus("far", 1)
    assert nikon.sent == [{"viewfinder": 1}, {"manualfocusdrive": 20.0}, {"viewfinder": 0}]


def test_a_body_that_cannot_drive_focus_says_so_and_leaves_live_view():
    body = FocusBody(CANON, refuse=True)
    with pytest.raises(CameraError, match="the body refused the focus move \\(is the lens's AF/MF switch on AF"):
        GPhotoCamera(body, retries=0).drive_focus("far", 3)
    assert body.sent == [{"viewfinder": 1}, {"viewfinder": 0}]  # live view off again, nothing else changed
    small = FocusBody((gp.GP_WIDGET_RADIO, "None", ["None", "Near 1", "Far 1"], None))
    with pytest.raises(CameraError, match="offers \\['None', 'Near 1', 'Far 1'\\], not 'Near 2'"):
        GPhotoCamera(small).drive_focus("near", 2)
    camera = GPhotoCamera()  # libgphoto2's virtual body has no focus drive
    try:
        with pytest.raises(CameraError, match="offers no tethered focus drive \\(no manualfocusdrive control\\)"):
            camera.drive_focus("near", 1)
    finally:
        camera.close()
