import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from defocus_common.scene import SceneError, parse_scene_info, read_scene, write_scene
from tests.support.scenes import make_scene


@pytest.fixture
def scene():
    rng = np.random.default_rng(0)
    aif = rng.uniform(0, 1, (12, 16, 3)).astype(np.float32)
    return make_scene(aif, np.full((12, 16), 1.6, dtype=np.float32), f_numbers=(4.0, 8.0))


def _write(tmp_path, scene):
    return write_scene(tmp_path / "scene", scene)


def _edit(root, change):
    doc = json.loads((root / "scene.json").read_text())
    change(doc)
    (root / "scene.json").write_text(json.dumps(doc))


def test_round_trip_keeps_every_field_and_array(tmp_path, scene):
    root = _write(tmp_path, scene)
    back = read_scene(root)
    assert back.info == scene.info
    for name, array in scene.frames.items():
        np.testing.assert_array_equal(back.frames[name], array)
    np.testing.assert_array_equal(back.realsense_depth_m, scene.realsense_depth_m)
    doc = json.loads((root / "scene.json").read_text())
    assert {"schema", "id", "name", "captured_at", "lens", "frames", "realsense", "calibration"} <= set(doc)
    assert set(doc["frames"][1]) == {"file", "f_number", "exposure_s", "iso", "role", "energy_factor"}
    assert doc["realsense"]["depth_units"] == "m"


def test_a_real_stop_beside_the_marked_one_survives_a_round_trip_and_is_what_the_lens_uses(tmp_path, scene):
    root = _write(tmp_path, scene)
    _edit(root, lambda d: d["frames"][0].update(aperture_f_number=22.627))
    info = read_scene(root).info
    assert info.aif.f_number == 22.0 and info.aif.optics_f_number == 22.627
    assert info.blurred[0].aperture_f_number is None and info.blurred[0].optics_f_number == info.blurred[0].f_number
    again = json.loads((write_scene(tmp_path / "copy", read_scene(root)) / "scene.json").read_text())
    assert again["frames"][0]["aperture_f_number"] == 22.627 and "aperture_f_number" not in again["frames"][1]


def test_whether_frames_diffract_is_recorded_and_real_frames_do_unless_told(tmp_path, scene):
    root = _write(tmp_path, scene)
    assert read_scene(root).info.diffraction is (scene.info.diffraction)
    _edit(root, lambda d: d.pop("diffraction"))
    assert read_scene(root).info.diffraction is True  # a scene that does not say: real frames always diffract
    _edit(root, lambda d: d.update(diffraction=False))
    again = json.loads((write_scene(tmp_path / "copy", read_scene(root)) / "scene.json").read_text())
    assert again["diffraction"] is False and "diffraction" not in again.get("extra", {})


def test_unknown_fields_survive_a_round_trip(tmp_path, scene):
    root = _write(tmp_path, scene)
    _edit(root, lambda d: d.update(operator="field team 3"))
    again = write_scene(tmp_path / "copy", read_scene(root))
    assert json.loads((again / "scene.json").read_text())["operator"] == "field team 3"


def test_never_overwrites(tmp_path, scene):
    root = _write(tmp_path, scene)
    before = (root / "aif.npy").read_bytes()
    with pytest.raises(FileExistsError, match="already holds scene.json, aif.npy"):
        write_scene(root, scene)
    assert (root / "aif.npy").read_bytes() == before


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda d: d.update(schema=3), "unknown schema version 3 \\(this reader knows \\(1, 2\\)\\)"),
        (lambda d: d.pop("schema"), "schema is missing"),
        (lambda d: d.update(id="../etc"), "id must be 1–64 characters"),
        (lambda d: d.update(captured_at="yesterday"), "captured_at must be an ISO 8601 time"),
        (lambda d: d["lens"].update(focal_length_m=-0.05), "lens.focal_length_m must be a finite number > 0, got -0.0"),
        (lambda d: d["lens"].update(focus_distance_m=0.04), "lens.focus_distance_m must be > lens.focal_length_m"),
        (lambda d: d["lens"].pop("pixel_pitch_m"), "lens.pixel_pitch_m is missing"),
        (lambda d: d["frames"][0].update(role="blurred"), "exactly one frame with role 'aif', found 0"),
        (lambda d: d["frames"][1].update(role="aif"), "exactly one frame with role 'aif', found 2"),
        (lambda d: d["frames"][1].update(role="dark"), "frames\\[1\\].role must be one of"),
        (lambda d: d["frames"][2].update(f_number=22), "frames\\[2\\].f_number equals the aif frame's"),
        (lambda d: d["frames"][2].update(role="focus_step"), "frames\\[2\\].focus_step must be one of \\('near', "
         "'far'\\) \\(the direction the focus was driven\\), got None"),
        (lambda d: d["frames"][2].update(role="focus_step", focus_step="up"), "focus_step must be one of"),
        (lambda d: d["frames"][2].update(focus_step="near"), "frames\\[2\\].focus_step belongs to a frame with role "
         "'focus_step', not 'blurred'"),
        (lambda d: [f.update(role="focus_step", focus_step="near") for f in d["frames"][1:]],
         "frames may hold one frame with role 'focus_step', found 2"),
        (lambda d: d["frames"][1].update(exposure_s="fast"),
         "frames\\[1\\].exposure_s must be a finite number > 0, got 'fast'"),
        (lambda d: d["frames"][1].update(iso=float("nan")), "frames\\[1\\].iso must be a finite number > 0, got nan"),
        (lambda d: d["frames"][0].update(energy_factor=2.0), "energy_factor of the aif frame must be 1"),
        (lambda d: d["frames"][0].update(aperture_f_number=28.0),
         "frames\\[0\\].aperture_f_number must be within a third of a stop of f_number \\(f/22\\), got 28"),
        (lambda d: d["frames"][1].update(aperture_f_number="wide"),
         "frames\\[1\\].aperture_f_number must be a finite number > 0"),
        (lambda d: d["frames"][1].update(file="../../x.npy"), "frames\\[1\\].file must be a plain file name"),
        (lambda d: d["frames"][2].update(file="f4.npy"), "frames\\[\\].file must be distinct"),
        (lambda d: d.update(frames=[]), "frames must be a non-empty list"),
        (lambda d: d["realsense"].update(depth_units="mm"), "realsense.depth_units must be 'm'"),
        (lambda d: d["realsense"].update(view="side"), "realsense.view must be one of"),
        (lambda d: d["realsense"]["intrinsics"].pop("fx"), "realsense.intrinsics.fx is missing"),
        (lambda d: d.update(calibration=[1, 2]), "calibration must be an object"),
        (lambda d: d.update(diffraction="yes"), "diffraction must be true or false, got 'yes'"),
        (lambda d: d.update(diffraction=1), "diffraction must be true or false, got 1"),
        (lambda d: d.update(calibration={"version": 1}), "scene.json: calibration: dslr is missing"),
        (lambda d: d["realsense"].update(view="realsense") or d["realsense"].pop("distortion"),
         "realsense.distortion is missing \\(required when view is 'realsense'\\)"),
        (lambda d: d["realsense"].update(view="realsense") or d["realsense"].pop("depth_to_color"),
         "realsense.depth_to_color is missing"),
        (lambda d: d["realsense"].update(distortion={"model": "fisheye", "coeffs": [0] * 5}),
         "realsense.distortion.model must be one of"),
        (lambda d: d["realsense"].update(distortion={"model": "none", "coeffs": [0] * 4}), "coeffs must list 5"),
        (lambda d: d["realsense"].update(depth_to_color={"rotation": [[1, 0, 0], [0, 1, 0], [0, 0, 2]],
                                                          "translation_m": [0, 0, 0]}), "must be a rotation"),
        (lambda d: d["realsense"].update(depth_to_color={"rotation": [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
                                                          "translation_m": [15, 0, 0]}), "must be in metres"),
    ],
)  # fmt: skip
def test_bad_metadata_is_named(tmp_path, scene, change, message):
    root = _write(tmp_path, scene)
    _edit(root, change)
    with pytest.raises(SceneError, match=message):
        read_scene(root)


def test_a_focus_stepped_frame_round_trips(tmp_path, scene):
    root = _write(tmp_path, scene)
    _edit(root, lambda d: d["frames"][2].update(role="focus_step", focus_step="far"))
    info = read_scene(root).info
    assert info.focus_stepped is not None and info.focus_stepped.focus_step == "far"
    assert [f.role for f in info.blurred] == ["blurred"] and info.focus_stepped.file == info.frames[2].file
    again = read_scene(write_scene(tmp_path / "copy", read_scene(root))).info
    assert again.focus_stepped == info.focus_stepped
    assert "focus_step" not in json.loads((root / "scene.json").read_text())["frames"][1]


def test_bad_arrays_are_named(tmp_path, scene):
    root = _write(tmp_path, scene)
    (root / "f8.npy").unlink()
    with pytest.raises(SceneError, match="frame f8.npy: file 'f8.npy' is missing"):
        read_scene(root)
    np.save(root / "f8.npy", np.zeros((12, 15, 3), np.float32))
    with pytest.raises(SceneError, match=r"frame f8.npy has shape \[12, 15, 3\], but the aif frame has \[12, 16, 3\]"):
        read_scene(root)
    np.save(root / "f8.npy", np.zeros((12, 16), np.float32))
    with pytest.raises(SceneError, match=r"must have shape \[H, W, 3\], got \[12, 16\]"):
        read_scene(root)
    np.save(root / "f8.npy", np.zeros((12, 16, 3), np.float64))
    with pytest.raises(SceneError, match="frame f8.npy must be float32, got float64"):
        read_scene(root)
    bad = np.zeros((12, 16, 3), np.float32)
    bad[3, 4, 1] = np.nan
    np.save(root / "f8.npy", bad)
    with pytest.raises(SceneError, match="frame f8.npy holds non-finite values"):
        read_scene(root)
    (root / "f8.npy").write_bytes(b"\x93NUMPY garbage")
    with pytest.raises(SceneError, match="'f8.npy' is not a readable .npy array"):
        read_scene(root)
    np.save(root / "f8.npy", np.array([{"a": 1}], dtype=object))
    with pytest.raises(SceneError, match="not a readable .npy array"):
        read_scene(root)
    np.save(root / "f8.npy", scene.frames["f8.npy"])
    np.save(root / "realsense_depth.npy", np.zeros((6, 8), np.float32))
    with pytest.raises(SceneError, match="with view 'aif' it must match the aif frame"):
        read_scene(root)
    np.save(root / "realsense_depth.npy", -np.ones((12, 16), np.float32))
    with pytest.raises(SceneError, match="must hold finite depths ≥ 0 m"):
        read_scene(root)


def test_not_a_scene(tmp_path):
    with pytest.raises(SceneError, match="scene.json is missing"):
        read_scene(tmp_path)
    (tmp_path / "scene.json").write_text("{not json")
    with pytest.raises(SceneError, match="scene.json is not valid JSON"):
        read_scene(tmp_path)
    (tmp_path / "scene.json").write_bytes(b"\xff\xfe")
    with pytest.raises(SceneError, match="scene.json is not UTF-8 text"):
        read_scene(tmp_path)


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda children: st.lists(children, max_size=3) | st.dictionaries(st.text(max_size=6), children, max_size=3),
    max_leaves=8,
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    path=st.lists(
        st.sampled_from(
            [
                "lens",
                "frames",
                0,
                1,
                "realsense",
                "intrinsics",
                "role",
                "file",
                "f_number",
                "schema",
                "id",
                "calibration",
                "energy_factor",
            ]
        ),
        min_size=1,
        max_size=3,
    ),
    value=json_values,
)
def test_fuzzed_metadata_parses_or_raises_scene_error(scene, path, value):
    doc = scene.info.to_json()
    target = doc
    for key in path[:-1]:
        try:
            target = target[key]
        except (KeyError, IndexError, TypeError):
            return
    try:
        target[path[-1]] = value
    except (TypeError, IndexError):
        return
    doc = json.loads(json.dumps(doc))  # as a scene.json file holds it (keys are strings)
    try:
        info = parse_scene_info(doc)
    except SceneError:
        return
    again = parse_scene_info(info.to_json())  # what it accepts, it writes back as it read it
    assert json.dumps(again.to_json(), sort_keys=True) == json.dumps(info.to_json(), sort_keys=True)


def test_atomic_writes_get_ordinary_file_modes(tmp_path):
    import os

    from defocus_common.files import write_atomic

    write_atomic(tmp_path / "x.bin", b"data")
    mask = os.umask(0)
    os.umask(mask)
    assert (tmp_path / "x.bin").stat().st_mode & 0o777 == 0o666 & ~mask


def test_schema_1_scenes_read_their_realsense_record_from_the_capture_section(scene):
    doc = scene.info.to_json()
    doc["schema"] = 1
    rs = doc["realsense"]
    rs["view"] = "realsense"
    del rs["distortion"], rs["depth_to_color"]
    rotation = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    lens = {"model": "brown_conrady", "coeffs": [0.1, -0.05, 0, 0, 0]}
    pose = {"rotation": rotation, "translation_m": [0.015, 0, 0]}
    doc["capture"] = {"realsense": {"depth_intrinsics": lens, "depth_to_color": pose}}
    info = parse_scene_info(doc)
    assert info.schema == 2 and info.realsense.distortion == lens and info.realsense.depth_to_color == pose
    assert parse_scene_info(info.to_json()) == info  # written as schema 2, with the section complete
    del doc["capture"]
    bare = parse_scene_info(doc)  # a schema-1 scene without the record: what it said, explicitly
    assert bare.realsense.distortion["model"] == "none" and bare.realsense.depth_to_color is None
    doc["capture"] = {"realsense": {"depth_to_color": {"rotation": [[2, 0, 0], [0, 1, 0], [0, 0, 1]],
                                                       "translation_m": [0, 0, 0]}}}  # fmt: skip
    with pytest.raises(SceneError, match="capture.realsense.depth_to_color.rotation must be a rotation"):
        parse_scene_info(doc)
