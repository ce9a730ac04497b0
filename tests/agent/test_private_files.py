"""What the rig captures and the server holds is its user's alone: a spool and a data folder written by the real
programs under a permissive umask (022) hold nothing another user may read, write or enter; a token file open to
other users is refused by both programs, naming the chmod."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest

from capture_agent.client import DepthClient
from tests.support.server_process import ServerProcess
from tests.support.service_attack import write_secret

TOKEN = "private-files-token-0123"


def _open_to_others(root: Path) -> list[str]:
    return [f"{p} {stat.filemode(p.lstat().st_mode)}" for p in [root, *root.rglob("*")] if p.lstat().st_mode & 0o077]


def _agent(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "capture_agent.cli", *args], capture_output=True, text=True,
                          timeout=600)  # fmt: skip


@pytest.fixture
def permissive_umask():
    before = os.umask(0o022)  # what a rig's login shell usually has; the programs start from it
    yield
    os.umask(before)


def test_spool_and_data_folder_are_private_under_a_permissive_umask(tmp_path, permissive_umask):
    tokens = write_secret(tmp_path / "tokens.txt", f"rig-a {TOKEN}\n")
    token = write_secret(tmp_path / "rig.token", TOKEN + "\n")
    rig = tmp_path / "rig.toml"
    rig.write_text(
        "[lens]\nfocal_length_mm = 50\nfocus_distance_m = 0.8\n[sensor]\npixel_pitch_um = 6.41\n"
        "[bracket]\niso = 100\nf_numbers = [22, 8]\nbase_exposure_s = 0.25\nworking_resolution = [96, 72]\n"
        f'[realsense]\nframes = 3\n[spool]\ndir = "spool"\n[server]\ntoken_file = "{token}"\n'
    )
    with ServerProcess(tmp_path / "data", "--token-file", str(tokens)) as server:
        captured = _agent("capture", "--rig", str(rig), "--scene", "desk", "--simulate", "--json")
        assert captured.returncode == 0, captured.stderr
        connect = ("--server", server.target, "--token-file", str(token))
        uploaded = _agent("upload", "--spool", str(tmp_path / "spool"), *connect)
        assert uploaded.returncode == 0, uploaded.stderr
        scene = tmp_path / "spool" / "done" / json.loads(captured.stdout)["scene_id"]
        solved = _agent("solve", str(scene), *connect, "-o", str(tmp_path / "spool" / "results" / "desk"))
        assert solved.returncode == 0, solved.stderr
        with DepthClient(server.target, token=TOKEN) as client:
            assert [j.state.label for j in client.jobs()] == ["finished"]
        deadline = time.monotonic() + 10
        while not list((tmp_path / "data").rglob("*.json")) and time.monotonic() < deadline:
            time.sleep(0.1)
    data_files = [p for p in (tmp_path / "data").rglob("*") if p.is_file()]
    assert any(p.name == "depth.npy" for p in data_files) and any(p.parent.name == "jobs" for p in data_files)
    assert (tmp_path / "spool" / "results" / "desk" / "depth.npy").is_file()
    assert _open_to_others(tmp_path / "spool") == [] and _open_to_others(tmp_path / "data") == []


def test_a_token_file_open_to_other_users_is_refused_by_both_programs(tmp_path, permissive_umask):
    tokens = tmp_path / "tokens.txt"
    tokens.write_text(f"rig-a {TOKEN}\n")
    tokens.chmod(0o644)
    served = subprocess.run(
        [sys.executable, "-m", "depth_server.cli", "serve", "--listen", "127.0.0.1:0", "--data-dir",
         str(tmp_path / "d"), "--token-file", str(tokens)], capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert served.returncode == 2 and f"run 'chmod 600 {tokens}'" in served.stderr
    assert "open to other users (mode 0644)" in served.stderr and not (tmp_path / "d").exists()
    token = tmp_path / "rig.token"
    token.write_text(TOKEN + "\n")
    token.chmod(0o640)
    sent = _agent("jobs", "list", "--server", "127.0.0.1:1", "--token-file", str(token))
    assert sent.returncode == 2 and f"run 'chmod 600 {token}'" in sent.stderr and "(mode 0640)" in sent.stderr
