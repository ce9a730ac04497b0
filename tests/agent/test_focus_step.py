"""The focus step on the capture side: the setting, the plan, the simulated drive (step, variation, backlash,
breathing, limits), a capture that keeps its bracket when the body cannot drive focus, and the scene it writes."""

import dataclasses
import json

import numpy as np
import pytest

from capture_agent.bracket import plan_bracket, run_bracket
from capture_agent.camera.base import CameraError, Choices, Exposure
from capture_agent.capture import capture_into
from capture_agent.rig import FocusStep, RigFileError, parse_focus_step, parse_rig
from capture_agent.sim.body import BodyModel
from capture_agent.sim.camera import EXPOSURES_S, F_NUMBERS, FOCUS_STEP_DIOPTERS, ISOS, SimulatedCamera
from capture_agent.sim.optics import render_defocus
from capture_agent.sim.rig import simulated_rig_for_scene
from defocus_common.documents import parse_toml
from defocus_common.errors import InputError
from defocus_common.resample import Similarity, sample
from defocus_common.scene import read_scene
from tests.agent.test_rig_and_bracket import RIG
from tests.support.agent_helpers import BRACKET, textured_scene

STEPPED = dataclasses.replace(BRACKET, f_numbers=(22.0, 8.0, 4.0), focus_step=FocusStep("near", 2))


@pytest.mark.parametrize(("text", "step"), [("near 2", FocusStep("near", 2)), ("far:1", FocusStep("far", 1)),
                                            ("off", None), (" near  3 ", FocusStep("near", 3))])  # fmt: skip
def test_the_setting_reads_as_written(text, step):
    assert parse_focus_step(text, "x") == step


@pytest.mark.parametrize("text", ["near", "near 4", "near 0", "up 2", "near two", "", 2])
def test_a_bad_setting_names_its_field(text):
    with pytest.raises(InputError, match="--focus-step must be 'near N', 'far N'"):
        parse_focus_step(text, "--focus-step")


def test_rig_toml_carries_it_off_by_default(tmp_path):
    assert parse_rig(parse_toml(RIG, "rig"), tmp_path / "rig.toml").bracket.focus_step is None
    doc = parse_toml(RIG.replace("base_exposure_s = 0.25", 'base_exposure_s = 0.25\nfocus_step = "far 1"'), "rig")
    assert parse_rig(doc, tmp_path / "rig.toml").bracket.focus_step == FocusStep("far", 1)
    doc["bracket"]["focus_step"] = "sideways 1"
    with pytest.raises(RigFileError, match="rig.toml: bracket.focus_step must be 'near N'"):
        parse_rig(doc, tmp_path / "rig.toml")


def test_the_plan_ends_with_the_step_at_the_widest_blurred_aperture():
    choices = Choices(F_NUMBERS, EXPOSURES_S, ISOS)
    plan = plan_bracket(STEPPED, choices)
    assert [(f.role, f.f_number) for f in plan] == [("aif", 22.0), ("blurred", 8.0), ("blurred", 4.0),
                                                     ("focus_step", 4.0)]  # fmt: skip
    assert plan[-1].exposure_s == plan[-2].exposure_s and plan[-1].focus_step == FocusStep("near", 2)
    at_eight = dataclasses.replace(STEPPED, focus_step=FocusStep("far", 1, 8.0))
    assert plan_bracket(at_eight, choices)[-1].f_number == 8.0
    with pytest.raises(CameraError, match="the focus step's f/22 must be one of the bracket's blurred apertures"):
        plan_bracket(dataclasses.replace(STEPPED, focus_step=FocusStep("far", 1, 22.0)), choices)


def test_the_simulated_drive_moves_by_its_step_varies_takes_up_backlash_and_stops_at_its_limits():
    scene = textured_scene()
    ideal = SimulatedCamera(scene, 0.05, 2.0)
    ideal.drive_focus("near", 2)
    assert 1 / ideal.focus_distance_m == pytest.approx(1 / 2.0 + FOCUS_STEP_DIOPTERS[2], rel=1e-12)
    ideal.drive_focus("far", 2)  # no backlash on the ideal body: back where it was
    assert ideal.focus_distance_m == pytest.approx(2.0, rel=1e-12)
    dslr = SimulatedCamera(scene, 0.05, 2.0, body=BodyModel.dslr(), seed=5)
    sizes = []
    for direction in ("near", "near", "far"):
        before = 1 / dslr.focus_distance_m
        dslr.drive_focus(direction, 2)
        sizes.append(abs(1 / dslr.focus_distance_m - before))
    assert sizes[0] != sizes[1] and all(abs(s / FOCUS_STEP_DIOPTERS[2] - 1) < 0.4 for s in sizes[:2])
    again = SimulatedCamera(scene, 0.05, 2.0, body=BodyModel.dslr(), seed=5)
    for direction in ("near", "near"):
        again.drive_focus(direction, 2)
    assert 1 / again.focus_distance_m == pytest.approx(1 / 2.0 + sizes[0] + sizes[1], rel=1e-12)  # seeded
    no_jitter = SimulatedCamera(scene, 0.05, 2.0, body=dataclasses.replace(BodyModel.dslr(), focus_jitter=0.0))
    no_jitter.drive_focus("near", 2)
    no_jitter.drive_focus("far", 2)  # the reversal loses the backlash
    assert 1 / no_jitter.focus_distance_m == pytest.approx(1 / 2.0 + BodyModel.dslr().focus_hysteresis_d)
    far = SimulatedCamera(scene, 0.05, 10.0)
    with pytest.raises(CameraError, match="far limit"):
        far.drive_focus("far", 3)
    near = SimulatedCamera(scene, 0.05, 0.45)
    with pytest.raises(CameraError, match="near limit"):
        near.drive_focus("near", 3)
    assert near.focus_distance_m == 0.45  # a refused move moves nothing


def test_the_refocused_frame_is_rendered_at_the_new_focus_and_breathes(monkeypatch):
    scene = textured_scene(48, 64)
    camera = SimulatedCamera(scene, 0.05, 2.0)
    camera.drive_focus("near", 3)
    focus, f = 1 / (1 / 2.0 + FOCUS_STEP_DIOPTERS[3]), 0.05
    scale = (focus / (focus - f)) / (2.0 / (2.0 - f))  # the thin lens's image distance v = f·F / (F − f)
    assert camera.magnification == pytest.approx(scale, rel=1e-12) and 1.05 < scale < 1.06
    lens = camera.lens.with_f_number(4.0)
    assert lens.focus_distance_m == pytest.approx(focus)
    np.testing.assert_allclose(camera.optical_image(4.0), render_defocus(scene.radiance, scene.depth_m, lens))
    moved = []

    def recording(image, similarity):
        moved.append(similarity)
        return sample(image, similarity)

    monkeypatch.setattr("capture_agent.sim.camera.sample", recording)
    camera.dng(Exposure(4.0, 1 / 60, 100.0))
    assert moved == [Similarity(scale=scale).inverse()]  # where the optical image lands on the sensor
    dslr = SimulatedCamera(scene, 0.05, 2.0, body=BodyModel.dslr())
    dslr.dng(Exposure(22.0, 0.25, 100.0))
    dslr.drive_focus("near", 3)
    dslr.dng(Exposure(4.0, 1 / 60, 100.0))
    first, stepped = dslr.truths
    assert first.magnification == 1.0 and first.focus_distance_m is None
    assert stepped.magnification == pytest.approx(dslr.magnification) and stepped.motion.scale == stepped.magnification
    assert stepped.focus_distance_m == pytest.approx(dslr.focus_distance_m)


def test_a_capture_with_the_step_writes_its_frame_and_says_the_focus_moved(tmp_path):
    camera, depth, settings = simulated_rig_for_scene(textured_scene(), 0.05, 1.5, STEPPED, realsense=False)
    report = capture_into(tmp_path / "s", camera, depth, settings, "stepped", "stepped-1")
    info = read_scene(tmp_path / "s").info
    assert [(f.role, f.f_number, f.focus_step) for f in info.frames] == [
        ("aif", 22.0, None), ("blurred", 8.0, None), ("blurred", 4.0, None), ("focus_step", 4.0, "near")]  # fmt: skip
    assert info.lens.focus_distance_m == pytest.approx(1.5)  # the bracket's, not the step's
    assert any("the focus was driven near 2 for the last frame and left there" in w for w in report.warnings)
    record = info.extra["capture"]["frames"][3]
    assert record["planned"]["focus_step"]["direction"] == "near"
    assert record["exif"]["focus_distance_m"] == pytest.approx(1 / (1 / 1.5 + FOCUS_STEP_DIOPTERS[2]), rel=1e-3)
    assert "focus_step" not in json.loads((tmp_path / "s" / "scene.json").read_text())["frames"][1]


def test_a_body_that_cannot_drive_focus_keeps_its_bracket_and_says_what_to_do(tmp_path):
    camera, depth, settings = simulated_rig_for_scene(textured_scene(), 0.05, 1.5, STEPPED, realsense=False)

    def refuse(direction, steps):
        raise CameraError("this body or lens offers no tethered focus drive (no manualfocusdrive control)")

    camera.drive_focus = refuse
    said = []
    shots = list(run_bracket(camera, plan_bracket(STEPPED, camera.choices()), said.append))
    assert [frame.role for frame, _, _ in shots] == ["aif", "blurred", "blurred"]
    assert said == ["no focus-step frame: this body or lens offers no tethered focus drive (no manualfocusdrive "
                    "control). Without it, near and far cannot be told apart: focus in front of the nearest object, "
                    "or give --side when solving"]  # fmt: skip
    report = capture_into(tmp_path / "s", camera, depth, settings, "kept", "kept-1")
    assert [f.role for f in read_scene(tmp_path / "s").info.frames] == ["aif", "blurred", "blurred"]
    assert any(w.startswith("no focus-step frame") for w in report.warnings)


def test_a_stepped_scene_solves_to_a_side_map_and_says_what_was_fitted(tmp_path):
    from defocus_common.results import SIDE_FAR, SIDE_NEAR, SIDE_UNDECIDED
    from defocus_common.solve_options import SolveRequest
    from depth_server.outputs.results import write_outputs
    from depth_server.solver.scene_solve import solve_scene

    camera, depth, settings = simulated_rig_for_scene(textured_scene(48, 64), 0.05, 1.5, STEPPED,
                                                      realsense_in_dslr_view=True)  # fmt: skip
    capture_into(tmp_path / "s", camera, depth, settings, "stepped", "stepped-1")
    scene = read_scene(tmp_path / "s")
    solved = solve_scene(scene, SolveRequest())
    assert [f.role for f in solved.frames] == ["blurred", "blurred", "focus_step"]
    write_outputs(tmp_path / "out", scene, solved)
    side = np.load(tmp_path / "out" / "side.npy")
    assert side.dtype == np.uint8 and side.shape == (48, 64)
    assert set(np.unique(side)) <= {SIDE_UNDECIDED, SIDE_NEAR, SIDE_FAR}
    record = json.loads((tmp_path / "out" / "solve.json").read_text())
    assert record["prior"]["focus_step"]["direction"] == "near" and record["prior"]["focus_step"]["diopters"] > 0
    assert sum(record["side"].values()) == pytest.approx(1.0)
    assert any(note.startswith("focus step near: fitted +") for note in record["notes"])
    for name in ("report_side.png", "report_focus_step_f4.png", "report_blurred_f4.png"):
        assert (tmp_path / "out" / name).is_file()
    assert "classic DfD" in " ".join(solved.baselines)  # scored beside the bracket's own classic baseline
