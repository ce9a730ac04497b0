"""What a newcomer meets, through the installed entry points: defaults that beat the baselines and say so,
timings named by stage, one-line errors that name the real cause and the fix, nothing left on disk by a
failed command, and provenance that says where each value came from."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from defocus_common.scene import read_scene

BIN = Path(sys.executable).parent
ROOT = Path(__file__).resolve().parents[2]


def run(tool: str, *args: str, cwd: Path, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / tool), *args], cwd=cwd, capture_output=True, text=True, timeout=timeout)


def one_line(result: subprocess.CompletedProcess, prefix: str) -> str:
    assert result.returncode == 2, (result.stdout, result.stderr)
    assert result.stderr.count("\n") == 1 and result.stderr.startswith(prefix), result.stderr
    return result.stderr


@pytest.fixture(scope="module")
def simulated(tmp_path_factory) -> Path:
    """``capture-agent simulate -o scenes/sim`` as the README has it: the shipped frame, the default bracket and
    body (a DSLR's)."""
    root = tmp_path_factory.mktemp("newcomer")
    result = run("capture-agent", "simulate", "-o", "scenes/sim", cwd=root)
    assert result.returncode == 0, result.stderr
    return root


def test_the_default_solve_uses_every_blurred_frame_and_scores_itself_beside_the_baselines(simulated):
    result = run("depth-server", "solve", "scenes/sim", "-o", "results/sim", cwd=simulated)
    assert result.returncode == 0, result.stderr
    out = simulated / "results" / "sim"
    record = json.loads((out / "solve.json").read_text())
    assert [f["f_number"] for f in record["frames"]] == [8.0, 4.0]  # simulate's f/22, f/8, f/4: both blurred
    metrics = json.loads((out / "metrics.json").read_text())
    flat = metrics["baselines"]["flat plane at the reference's median depth"]
    classic = metrics["baselines"]["classic DfD: the cost volume with the AIF taken as sharp"]
    assert metrics["abs_rel"] < classic["abs_rel"] < flat["abs_rel"] and metrics["warnings"] == []
    assert f"AbsRel {metrics['abs_rel']:.3f}" in result.stdout
    assert f"flat plane at the reference's median depth: AbsRel {flat['abs_rel']:.3f}" in result.stdout
    assert "warning" not in result.stderr
    # timings named by stage; no iterations ran, so none are timed; an open bound is JSON's null
    assert set(record["timings"]) == {"self_calibration_s", "cost_volume_s", "setup_s", "total_s", "classic_dfd_s",
                                      "writing_s"}  # fmt: skip
    # the default (DSLR) body's frames were mis-exposed, vignetted and moved: each is measured and undone, and the
    # last lines say what was found
    assert [c["applied"] for c in record["self_calibration"]] == [dict(pose=True, gain=True, vignetting=True)] * 2
    assert "self-calibration f/8: gain R/G/B " in result.stdout and "self-calibration f/4: gain R/G/B " in result.stdout
    assert "self-calibration f/8: gain R/G/B 1.000/1.000/1.000" not in result.stdout
    assert record["prior"]["cost_volume"]["bounds_m"][1] is None and record["iterations_run"] == 0
    page = (out / "report.html").read_text()
    assert "the cost volume's depth, not refined (the iterations option applies to --dfd-refine)" in page
    assert "0 iterations" not in page and "cost volume</td>" in page
    assert "25% of the depth colour range" in page


@pytest.mark.parametrize(
    ("f_numbers", "message"),
    [
        ("22,0", "--f-numbers: the simulated body has no f/0: it offers third stops from f/1.4 to f/22"),
        ("22,-8", "--f-numbers: the simulated body has no f/-8"),
        ("22,8,8", "--f-numbers: the apertures must be distinct, got 22,8,8"),
        ("22", "--f-numbers needs at least two apertures"),
    ],
)
def test_simulate_refuses_a_bracket_its_body_cannot_shoot(tmp_path, f_numbers, message):
    err = one_line(run("capture-agent", "simulate", "-o", "s", f"--f-numbers={f_numbers}", cwd=tmp_path),
                   "capture-agent simulate: ")  # fmt: skip
    assert message in err and not (tmp_path / "s").exists()


def test_a_failed_simulate_leaves_nothing_in_the_way(tmp_path, monkeypatch, capsys):
    import capture_agent.capture as capture
    from capture_agent.cli import main

    real = capture.capture_into

    def full_disk(folder, *args, **kwargs):
        (Path(folder) / "raw").mkdir(parents=True)
        (Path(folder) / "raw" / "01_f22.dng").write_bytes(b"half")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(capture, "capture_into", full_disk)
    assert main(["simulate", "-o", str(tmp_path / "s"), "--resolution", "96x72"]) == 2
    assert "the disk is full" in capsys.readouterr().err and not (tmp_path / "s").exists()
    monkeypatch.setattr(capture, "capture_into", real)
    assert main(["simulate", "-o", str(tmp_path / "s"), "--resolution", "96x72"]) == 0  # the retry just works


def test_a_missing_server_extra_is_named_with_its_fix(tmp_path, monkeypatch, capsys):
    from capture_agent.cli import main as agent
    from defocus_common.cli import args as cli_args
    from depth_server.cli import main as server

    monkeypatch.setattr(cli_args, "SERVER_MODULES", (*cli_args.SERVER_MODULES, "no_such_module_here"))
    assert server(["serve", "--data-dir", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err
    assert "depth-server serve: the depth server needs the 'server' extra" in err and "no_such_module_here" in err
    assert "pip install -e '.[server]'" in err and not (tmp_path / "d").exists()
    assert agent(["demo", "-o", str(tmp_path / "demo")]) == 2
    assert "needs the 'server' extra" in capsys.readouterr().err


def test_ctrl_c_on_a_watching_upload_is_130(tmp_path):
    (tmp_path / "spool" / "pending").mkdir(parents=True)
    watcher = subprocess.Popen(
        [str(BIN / "capture-agent"), "upload", "--spool", "spool", "--watch", "0.2", "--server", "127.0.0.1:9"],
        cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        time.sleep(3.0)
        watcher.send_signal(signal.SIGINT)
        watcher.communicate(timeout=60)
    finally:
        if watcher.poll() is None:
            watcher.kill()
    assert watcher.returncode == 130


def test_ctrl_c_before_any_frame_says_nothing_was_kept(tmp_path, monkeypatch, capsys):
    import capture_agent.capture as capture
    from capture_agent.cli import main

    assert main(["init-rig", "-o", str(tmp_path / "rig.toml")]) == 0

    def interrupted(camera, depth, settings, spool, scene, progress=None):
        spool.begin(scene or "desk")  # the capture's folder, made before its first frame
        raise KeyboardInterrupt

    monkeypatch.setattr(capture, "capture_scene", interrupted)
    assert main(["capture", "--rig", str(tmp_path / "rig.toml"), "--scene", "desk", "--simulate"]) == 130
    assert "stopped before any frame was captured; nothing was kept" in capsys.readouterr().err
    assert not any((tmp_path / "spool" / ".partial").iterdir())


def test_capture_simulate_shoots_at_the_rigs_pitch_and_records_it(tmp_path):
    assert run("capture-agent", "init-rig", "-o", "rig.toml", cwd=tmp_path).returncode == 0
    assert "f_numbers = [22, 16]" in (tmp_path / "rig.toml").read_text()
    result = run("capture-agent", "capture", "--rig", "rig.toml", "--scene", "desk", "--simulate", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    (scene,) = (tmp_path / "spool" / "pending").iterdir()
    info = read_scene(scene, mmap=True, values=False).info
    assert info.lens.pixel_pitch_m == pytest.approx(2 * 6.41e-6)  # the frame is half the simulated sensor
    assert [f.f_number for f in info.frames] == [22.0, 16.0]
    assert info.diffraction is True  # the simulated rig's body is a DSLR's: its frames diffract as a real lens's
    capture = info.extra["capture"]
    assert capture["pixel_pitch_source"] == "rig.toml" and capture["sensor_pixel_pitch_m"] == pytest.approx(6.41e-6)


def test_the_readme_import_runs_and_a_known_wrong_exif_value_can_be_overridden(simulated):
    result = run("capture-agent", "import", "scenes/sim/raw/", "-o", "scenes/desk", cwd=simulated)
    assert result.returncode == 0, result.stderr
    capture = read_scene(simulated / "scenes" / "desk", mmap=True, values=False).info.extra["capture"]
    assert capture["pixel_pitch_source"] == "exif" and capture["focus_distance_source"] == "exif"

    result = run("capture-agent", "import", "scenes/sim/raw/", "-o", "scenes/a", "--focus-m", "1.2", cwd=simulated)
    assert result.returncode == 0 and "using the files' (--override-exif uses --focus-m's)" in result.stderr
    assert read_scene(simulated / "scenes" / "a", mmap=True, values=False).info.lens.focus_distance_m == 0.8
    args = ["import", "scenes/sim/raw/", "-o", "scenes/b", "--focus-m", "1.2", "--f-numbers", "22,8,4.5",
            "--override-exif"]  # fmt: skip
    assert run("capture-agent", *args, cwd=simulated).returncode == 0
    info = read_scene(simulated / "scenes" / "b", mmap=True, values=False).info
    assert info.lens.focus_distance_m == 1.2 and [f.f_number for f in info.frames] == [22.0, 8.0, 4.5]
    capture = info.extra["capture"]
    assert capture["focus_distance_source"] == "the command line, over the files' EXIF 0.8 m"
    assert capture["frames"][2]["exposure_sources"]["f_number"] == "the command line, over the file's 4"


def test_an_image_given_as_raw_is_refused_with_the_flag_that_reads_it(tmp_path):
    for name in ("a.png", "b.png"):
        Image.fromarray(np.zeros((16, 16, 3), np.uint8)).save(tmp_path / name)
    err = one_line(run("capture-agent", "import", "a.png", "b.png", "-o", "s", cwd=tmp_path), "capture-agent import: ")
    assert "a.png: not a RAW file LibRaw can read" in err and "it is a PNG image: for 8-bit sRGB" in err
    assert "pass --srgb" in err and not (tmp_path / "s").exists()


def test_a_bad_solve_option_is_named_by_its_flag(simulated):
    result = run("depth-server", "solve", "scenes/sim", "-o", "results/x", "--iterations", "-3", cwd=simulated)
    assert (
        one_line(result, "depth-server solve: ") == "depth-server solve: --iterations must be an integer ≥ 1, got -3\n"
    )
    assert not (simulated / "results" / "x").exists()
