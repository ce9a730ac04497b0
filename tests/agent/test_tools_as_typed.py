"""The three tools as a user types them (subprocesses): --version and --help, mistakes answered in one line, jobs
managed from the command line, Ctrl-C that cancels the server's job, tokens that are missing or wrong."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.support.server_process import InProcessServer
from tests.support.service_attack import write_secret

ROOT = Path(__file__).parents[2]
TOOLS = {"capture-agent": "capture_agent.cli", "depth-server": "depth_server.cli", "rig-calib": "calib.cli"}
TOKEN = "rig-token-0123456789abcdef"


def run(tool: str, *args: str, cwd: Path = ROOT, timeout: float = 300) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run(
        [sys.executable, "-m", TOOLS[tool], *args], cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env
    )


def one_line(result: subprocess.CompletedProcess, prefix: str) -> str:
    assert result.returncode == 2, (result.stdout, result.stderr)
    assert result.stderr.count("\n") == 1 and result.stderr.startswith(prefix), result.stderr
    return result.stderr


@pytest.mark.parametrize("tool", TOOLS)
def test_every_tool_has_a_version_and_help_with_defaults(tool):
    version = run(tool, "--version")
    assert version.returncode == 0 and version.stdout.startswith(f"{tool} ")
    command = {"capture-agent": "simulate", "depth-server": "render-sample", "rig-calib": "board"}[tool]
    text = run(tool, command, "--help").stdout
    wanted = {"capture-agent": "(default: 22,8,4)", "depth-server": "(default: 4,8,16)", "rig-calib": "(default: 7x5)"}
    assert wanted[tool] in " ".join(text.split())


def test_one_naming_scheme_across_tools():
    helps = " ".join(run(t, c, "--help").stdout for t, c in (("capture-agent", "simulate"), ("capture-agent", "import"),
                                                           ("depth-server", "render-sample")))  # fmt: skip
    for flag in ("--focus-m", "--focal-length-mm", "--pixel-pitch-um", "--f-numbers"):
        assert helps.count(flag) >= 3, flag
    for old in ("--focus-distance-m", "--focal-length-m ", "--pixel-pitch-m ", "--f-number "):
        assert old not in helps


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    folder = tmp_path_factory.mktemp("cli") / "scene"
    assert run("capture-agent", "simulate", "-o", str(folder), "--resolution", "64x48").returncode == 0
    return folder


def test_mistakes_are_answered_in_the_users_words(tmp_path, scene):
    err = one_line(run("capture-agent", "simulate", "--color", "c.png", "--depth", "d.npy", "--fx", "500", "-o",
                       str(tmp_path / "x")), "capture-agent simulate: ")  # fmt: skip
    assert err.endswith("c.png: no such file\n")
    nowhere = ["--server", "127.0.0.1:9"]
    err = one_line(run("capture-agent", "solve", str(scene / "scene.json"), "-o", str(tmp_path / "o"), *nowhere),
                   "capture-agent solve: ")  # fmt: skip
    assert f"pass the scene's folder, {scene}, not its scene.json" in err
    (tmp_path / "afile").write_text("")
    err = one_line(run("capture-agent", "solve", str(scene), "-o", str(tmp_path / "afile"), *nowhere), "capture-agent")
    assert "afile: is a file; -o names an output folder" in err
    # solve options are checked against the scene before anything is sent (nothing listens on port 9)
    err = one_line(run("capture-agent", "solve", str(scene), "-o", str(tmp_path / "o"), *nowhere, "--blurred", "5.6"),
                   "capture-agent solve: ")  # fmt: skip
    assert "no blurred frame at f/5.6; it has f/8" in err
    bare = run("capture-agent", "upload", str(scene), "--server", "example.org")
    assert bare.returncode == 2 and "expected HOST:PORT" in bare.stderr
    started = time.monotonic()
    err = one_line(run("capture-agent", "upload", str(scene), "--server", "no-such-host.invalid:50051"), "capture")
    assert "cannot resolve host 'no-such-host.invalid'" in err and time.monotonic() - started < 30
    err = one_line(run("capture-agent", "upload", str(scene), *nowhere, "--token-file", str(tmp_path / "t")), "ca")
    assert f"{tmp_path / 't'}: no such file (--token-file)" in err
    write_secret(tmp_path / "short", "abc\n")
    err = one_line(run("capture-agent", "upload", str(scene), *nowhere, "--token-file", str(tmp_path / "short")), "c")
    assert "at least 16 characters; this one has 3" in err
    for command in (["status", "--spool", str(tmp_path / "typo")], ["upload", "--spool", str(tmp_path / "typo"),
                                                                     *nowhere]):  # fmt: skip
        err = one_line(run("capture-agent", *command), "capture-agent")
        assert "typo: no spool there" in err and not (tmp_path / "typo").exists()
    as_json = run("capture-agent", "upload", str(tmp_path / "missing"), *nowhere, "--json")
    assert as_json.returncode == 2 and json.loads(as_json.stdout)["error"].endswith("missing: no such folder")
    np.save(tmp_path / "depth_mm.npy", np.full((48, 64), 1800.0, np.float32))
    from PIL import Image

    Image.fromarray(np.full((48, 64, 3), 128, np.uint8)).save(tmp_path / "c.png")
    err = one_line(run("capture-agent", "simulate", "--color", str(tmp_path / "c.png"), "--depth",
                       str(tmp_path / "depth_mm.npy"), "--fx", "60", "-o", str(tmp_path / "mm")),
                   "capture-agent simulate: ")  # fmt: skip
    assert "(millimetres?)" in err and not (tmp_path / "mm").exists()


def test_odd_sizes_are_cropped_and_said(tmp_path):
    from PIL import Image

    Image.fromarray(np.full((49, 65, 3), 128, np.uint8)).save(tmp_path / "c.png")
    np.save(tmp_path / "d.npy", np.full((49, 65), 1.8, np.float32))
    result = run("capture-agent", "simulate", "--color", str(tmp_path / "c.png"), "--depth", str(tmp_path / "d.npy"),
                 "--fx", "60", "-o", str(tmp_path / "s"), "--no-realsense")  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "cropped to 64×48" in result.stderr
    warnings = json.loads((tmp_path / "s" / "scene.json").read_text())["capture"]["warnings"]
    assert any("the image is 65×49; cropped to 64×48" in w for w in warnings)


def test_init_rig_writes_a_rig_that_captures(tmp_path):
    rig = tmp_path / "rig.toml"
    assert run("capture-agent", "init-rig", "-o", str(rig)).returncode == 0
    err = one_line(run("capture-agent", "init-rig", "-o", str(rig)), "capture-agent init-rig: ")
    assert "never overwritten" in err
    result = run("capture-agent", "capture", "--rig", str(rig), "--scene", "first", "--simulate", "--json")
    assert result.returncode == 0, result.stderr
    assert Path(json.loads(result.stdout)["scene_dir"]).parent == tmp_path / "spool" / "pending"


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    folder = tmp_path_factory.mktemp("server")
    write_secret(folder / "tokens.txt", f"rig-a {TOKEN}\n")
    write_secret(folder / "rig.token", TOKEN + "\n")
    with InProcessServer(folder / "data", "--token-file", str(folder / "tokens.txt")) as process:
        yield process, folder / "rig.token"


def test_tokens_missing_or_wrong_are_told_apart(tmp_path, scene, server):
    process, _ = server
    err = one_line(run("capture-agent", "upload", str(scene), "--server", process.target), "capture-agent upload: ")
    assert "wants a token and none was sent: pass --token-file" in err
    (tmp_path / "wrong").write_text("x" * 20)
    err = one_line(run("capture-agent", "upload", str(scene), "--server", process.target, "--token-file",
                       str(tmp_path / "wrong")), "capture-agent upload: ")  # fmt: skip
    assert f"refused the token from {tmp_path / 'wrong'}" in err


def test_jobs_from_the_command_line(tmp_path, scene, server):
    process, token = server
    connect = ["--server", process.target, "--token-file", str(token)]
    detached = run("capture-agent", "solve", str(scene), "-o", str(tmp_path / "unused"), "--detach", *connect)
    assert detached.returncode == 0, detached.stderr
    job = detached.stdout.strip()
    assert len(job) == 32 and f"jobs watch {job}" in detached.stderr
    watched = run("capture-agent", "jobs", "watch", job, *connect)
    assert watched.returncode == 0 and watched.stdout.strip() == f"job {job}: finished", watched.stderr
    fetched = run("capture-agent", "jobs", "result", job, "-o", str(tmp_path / "out"), *connect, "--json")
    assert fetched.returncode == 0, fetched.stderr
    assert json.loads(fetched.stdout)["job_id"] == job and (tmp_path / "out" / "depth.npy").is_file()
    listed = json.loads(run("capture-agent", "jobs", "list", *connect, "--json").stdout)
    assert {"job_id": job, "state": "finished"}.items() <= next(j for j in listed if j["job_id"] == job).items()
    err = one_line(run("capture-agent", "jobs", "result", "0" * 32, "-o", str(tmp_path / "o2"), *connect), "capture")
    assert "NOT_FOUND" in err


def test_ctrl_c_cancels_the_servers_job(tmp_path, scene, server):
    process, token = server
    connect = ["--server", process.target, "--token-file", str(token)]
    long_job = ["--dfd-refine", "--iterations", "200000"]
    child = subprocess.Popen(
        [sys.executable, "-m", TOOLS["capture-agent"], "solve", str(scene), "-o", str(tmp_path / "out"), *connect,
         *long_job], cwd=ROOT, stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
        # as at a terminal: a suite started in the background (a non-interactive shell's `&`) ignores SIGINT,
        # and a child inherits that
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )  # fmt: skip
    try:
        line = child.stderr.readline()
        while line and not line.startswith("job "):
            line = child.stderr.readline()
        job = line.split()[1]
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:  # until the server reports it running
            listed = json.loads(run("capture-agent", "jobs", "list", *connect, "--json").stdout)
            if next(j for j in listed if j["job_id"] == job)["state"] == "running":
                break
            time.sleep(0.5)
        os.kill(child.pid, signal.SIGINT)
        _, err = child.communicate(timeout=120)
    finally:
        if child.poll() is None:
            child.kill()
    assert child.returncode == 130, err
    assert err.splitlines()[-1] == f"capture-agent solve: stopped; job {job} cancelled on the server"
    assert "Traceback" not in err
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        listed = json.loads(run("capture-agent", "jobs", "list", *connect, "--json").stdout)
        state = next(j for j in listed if j["job_id"] == job)["state"]
        if state != "running":
            break
        time.sleep(0.5)
    assert state == "cancelled"


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--token-file", "nope.txt"], "nope.txt: no such file or folder"),
        (["--listen", "999.1.1.1:5"], "--listen 999.1.1.1:5: cannot bind"),
    ],
)
def test_a_serve_that_fails_leaves_no_folders_and_one_line(tmp_path, flags, message):
    result = run("depth-server", "serve", "--data-dir", str(tmp_path / "new" / "data"), *flags, cwd=tmp_path)
    assert message in one_line(result, "depth-server serve: ")
    assert not (tmp_path / "new").exists()


def test_a_bug_keeps_its_traceback_and_input_errors_are_one_line(monkeypatch, capsys):
    from capture_agent import cli
    from defocus_common.errors import InputError

    def bug(args):
        raise ValueError("an index went wrong")

    def mistake(args):
        raise InputError("--thing must be > 0, got -1")

    monkeypatch.setitem(cli.COMMANDS, "status", bug)
    with pytest.raises(ValueError, match="an index went wrong"):
        cli.main(["status"])
    monkeypatch.setitem(cli.COMMANDS, "status", mistake)
    assert cli.main(["status"]) == 2
    assert capsys.readouterr().err == "capture-agent status: --thing must be > 0, got -1\n"


def test_status_of_a_rig_that_has_not_captured_yet_creates_nothing(tmp_path):
    rig = tmp_path / "rig.toml"
    assert run("capture-agent", "init-rig", "-o", str(rig)).returncode == 0
    result = run("capture-agent", "status", "--rig", str(rig))
    assert result.returncode == 0 and f"spool {tmp_path / 'spool'}: none yet" in result.stdout
    assert not (tmp_path / "spool").exists()
