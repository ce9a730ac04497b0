"""``capture-agent`` commands end to end: simulate, capture --simulate, upload from the spool, status, errors."""

import itertools
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from capture_agent.cli import main
from defocus_common.sample import sample_dir
from defocus_common.scene import read_scene
from tests.support.server_process import InProcessServer

ROOT = Path(__file__).parents[2]


def _rig(tmp_path: Path, **extra: str) -> Path:
    path = tmp_path / "rig.toml"
    path.write_text(
        "[lens]\nfocal_length_mm = 50\nfocus_distance_m = 0.8\n[sensor]\npixel_pitch_um = 6.41\n"
        "[bracket]\niso = 100\nf_numbers = [22, 8, 11]\nbase_exposure_s = 0.25\nworking_resolution = [160, 120]\n"
        '[realsense]\nframes = 10\n[spool]\ndir = "spool"\n' + "".join(extra.values())
    )
    return path


def test_simulate_the_shipped_frame(tmp_path, capsys):
    assert main(["simulate", "-o", str(tmp_path / "s"), "--resolution", "160x120", "--f-numbers", "22,8,4"]) == 0
    assert "captured scene s" in capsys.readouterr().out
    scene = read_scene(tmp_path / "s")
    assert scene.aif_image.shape == (120, 160, 3) and [f.f_number for f in scene.info.frames] == [22.0, 8.0, 4.0]
    # the simulated RealSense sits on the hot shoe; the scene carries the exact rig calibration
    assert scene.info.realsense.view == "realsense" and scene.realsense_depth_m.shape == (120, 160)
    pose = scene.info.calibration.doc["realsense_from_dslr"]
    centre = -np.asarray(pose["R"]).T @ np.asarray(pose["t"])
    np.testing.assert_allclose(centre, [0.03, -0.07, 0.0], atol=1e-12)
    assert scene.info.calibration.doc["dslr"]["size"] == [320, 240]
    # pixel pitch from f / fx: TUM's fx = 525 px at 640 wide, a quarter at 160
    assert scene.info.lens.pixel_pitch_m == pytest.approx(0.05 / (525.0 / 4), rel=1e-6)
    assert main(["simulate", "-o", str(tmp_path / "s")]) == 2
    assert "already exists" in capsys.readouterr().err


def test_simulate_from_user_files(tmp_path, capsys):
    rgb = np.asarray(Image.open(sample_dir() / "color.png").convert("RGB"))[:96, :128]
    Image.fromarray(rgb).save(tmp_path / "c.png")
    depth = np.linspace(1.0, 3.0, 128, dtype=np.float32)[None].repeat(96, 0)
    np.save(tmp_path / "d.npy", depth)
    Image.fromarray((depth * 1000).astype(np.uint16)).save(tmp_path / "d.png")
    base = ["simulate", "--color", str(tmp_path / "c.png"), "--fx", "100"]
    assert main([*base, "--depth", str(tmp_path / "d.npy"), "-o", str(tmp_path / "a"), "--no-realsense"]) == 0
    assert main([*base, "--depth", str(tmp_path / "d.png"), "--depth-scale", "1000", "-o", str(tmp_path / "b")]) == 0
    a, b = read_scene(tmp_path / "a"), read_scene(tmp_path / "b")
    assert a.realsense_depth_m is None and b.realsense_depth_m is not None
    assert a.info.lens.pixel_pitch_m == pytest.approx(0.05 / 100)
    assert main([*base, "--depth", str(tmp_path / "d.npy"), "--pixel-pitch-um", "32", "-o", str(tmp_path / "p")]) == 0
    assert read_scene(tmp_path / "p").info.lens.pixel_pitch_m == pytest.approx(32e-6)
    np.testing.assert_allclose(a.aif_image, b.aif_image, rtol=0.2, atol=0.02)  # same scene, other noise draw
    capsys.readouterr()
    assert main([*base, "--depth", str(tmp_path / "d.png"), "-o", str(tmp_path / "c")]) == 2
    assert "needs --depth-scale" in capsys.readouterr().err
    assert main(["simulate", "--color", str(tmp_path / "c.png"), "--depth", str(tmp_path / "d.npy"), "-o", "x"]) == 2
    assert "--fx" in capsys.readouterr().err


def test_capture_upload_and_status(tmp_path, capsys):
    rig = _rig(tmp_path)
    assert main(["capture", "--rig", str(rig), "--scene", "bench top", "--simulate", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["scene_id"].startswith("bench-top-") and Path(report["scene_dir"]).parent.name == "pending"
    scene = read_scene(report["scene_dir"])
    assert [f.f_number for f in scene.info.frames] == [22.0, 11.0, 8.0]
    assert scene.info.extra["capture"]["realsense"]["frames_averaged"] == 10
    assert main(["status", "--rig", str(rig), "--json"]) == 0
    status = json.loads(capsys.readouterr().out)
    assert status["spool"]["pending"] == [report["scene_id"]] and "camera" in status and "realsense" in status
    with InProcessServer(tmp_path / "data") as server:
        assert main(["upload", "--spool", str(tmp_path / "spool"), "--server", server.target]) == 0
        out = capsys.readouterr().out
        assert f"uploaded {report['scene_id']}" in out and "1 scene(s) uploaded; 0 pending" in out
        done = tmp_path / "spool" / "done" / report["scene_id"]
        from capture_agent.client import DepthClient

        seen = []
        assert main(["simulate", "-o", str(tmp_path / "other"), "--resolution", "96x72"]) == 0
        with DepthClient(server.target) as client:
            client.upload(tmp_path / "other", lambda done_bytes, total: seen.append((done_bytes, total)))
        assert seen and seen[-1][0] == seen[-1][1] and all(a[0] <= b[0] for a, b in itertools.pairwise(seen))
        # the server scores the scene through the rig calibration the simulated rig carries
        solved = ["solve", str(done), "--server", server.target, "-o", str(tmp_path / "result"), "--iterations", "20"]
        assert main(solved) == 0
        metrics = json.loads((tmp_path / "result" / "metrics.json").read_text())
        assert metrics["view"] == "realsense" and metrics["valid_pixels"] > 1000
    assert json.loads((done / "upload.json").read_text())["server_scene_id"]
    read_scene(done)


@pytest.mark.parametrize(
    ("rig", "message"),
    [
        (None, "does not exist"),
        (("f_numbers = [22, 8, 11]", "f_numbers = [22, 7]"), "does not offer f-number 7 (nearest: 7.1"),
        (("frames = 10", "frames = 0"), "realsense.frames must be an integer in [1, 10000]"),
        (("iso = 100", "iso = 'a lot'"), "bracket.iso must be a number"),
    ],
)
def test_errors_are_one_line(tmp_path, capsys, rig, message):
    path = tmp_path / "missing.toml"
    if rig is not None:
        path = _rig(tmp_path)
        path.write_text(path.read_text().replace(*rig))
    assert main(["capture", "--rig", str(path), "--scene", "x", "--simulate"]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and err.startswith("capture-agent capture: ")


def test_simulated_capture_with_a_real_rigs_resolution(tmp_path, capsys):
    rig = _rig(tmp_path)
    rig.write_text(rig.read_text().replace("working_resolution = [160, 120]", "working_resolution = [1126, 750]"))
    assert main(["capture", "--rig", str(rig), "--scene", "x", "--simulate", "--json"]) == 0
    captured = capsys.readouterr()
    assert "capturing at that instead of bracket.working_resolution 1126×750" in captured.err
    assert read_scene(json.loads(captured.out)["scene_dir"]).aif_image.shape == (480, 640, 3)


def test_capture_without_hardware_says_what_to_do(tmp_path, capsys):
    rig = _rig(tmp_path)
    code = subprocess.run(
        [sys.executable, "-m", "capture_agent.cli", "capture", "--rig", str(rig), "--scene", "x"],
        cwd=ROOT, capture_output=True, text=True, env={"PATH": "/usr/bin:/bin", "HOME": str(tmp_path)}, timeout=120,
    )  # fmt: skip
    assert code.returncode == 2 and "no camera found" in code.stderr and "Traceback" not in code.stderr


def test_the_agent_never_imports_torch():
    script = (
        "import sys, capture_agent.cli, capture_agent.capture, capture_agent.client, capture_agent.camera.gphoto, "
        "capture_agent.realsense, capture_agent.sim.rig, capture_agent.spool, capture_agent.web.app, "
        "capture_agent.web.console; "
        "assert 'torch' not in sys.modules, 'torch was imported'"
    )
    subprocess.run([sys.executable, "-c", script], cwd=ROOT, check=True, timeout=120)


def test_watching_uploader_waits_for_a_late_server(tmp_path):
    import signal
    import time

    from tests.support.server_process import free_port

    assert main(["simulate", "-o", str(tmp_path / "scene"), "--resolution", "96x72"]) == 0
    spool = tmp_path / "spool"
    (spool / "pending").mkdir(parents=True)
    (tmp_path / "scene").rename(spool / "pending" / "scene")
    port = free_port()
    watcher = subprocess.Popen(
        [sys.executable, "-m", "capture_agent.cli", "upload", "--spool", str(spool), "--watch", "0.2",
         "--server", f"127.0.0.1:{port}"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        time.sleep(1.0)  # the server is not there yet
        with InProcessServer(tmp_path / "data", port=port):
            deadline = time.monotonic() + 120
            while not (spool / "done" / "scene").exists() and time.monotonic() < deadline:
                time.sleep(0.2)
        watcher.send_signal(signal.SIGTERM)
        out, err = watcher.communicate(timeout=120)
    finally:
        if watcher.poll() is None:
            watcher.kill()
    assert watcher.returncode == 0, err
    assert (spool / "done" / "scene" / "upload.json").is_file()
    assert "uploaded scene as scene" in out and "1 scene(s) uploaded, 0 pending" in out


def test_a_folder_that_is_no_scene_is_skipped_by_upload_and_status_prints_names_safely(tmp_path, capsys):
    rig = _rig(tmp_path)
    assert main(["capture", "--rig", str(rig), "--scene", "desk", "--simulate", "--json"]) == 0
    scene_id = json.loads(capsys.readouterr().out)["scene_id"]
    hostile = "x\x1b[31m\nFAKE line"
    (tmp_path / "spool" / "pending" / hostile).mkdir()
    assert main(["status", "--rig", str(rig)]) == 0
    out = capsys.readouterr().out
    assert "\x1b" not in out and "\nFAKE line" not in out and "pending x\\x1b[31m\\nFAKE line" in out
    with InProcessServer(tmp_path / "data") as server:
        assert main(["upload", "--spool", str(tmp_path / "spool"), "--server", server.target]) == 0
    captured = capsys.readouterr()
    assert f"uploaded {scene_id}" in captured.out and "1 scene(s) uploaded; 1 pending" in captured.out
    assert "pending/x\\x1b[31m\\nFAKE line skipped, not a readable scene" in captured.err and "\x1b" not in captured.err
    assert (tmp_path / "spool" / "pending" / hostile).is_dir()
