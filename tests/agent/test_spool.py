"""The spool: atomic scenes, a kill between frames, a full disk, and upload acknowledgement."""

import hashlib
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from capture_agent import spool as spool_module
from capture_agent.capture import capture_scene
from capture_agent.exif import RawFileError
from capture_agent.raw import decode_raw
from capture_agent.sim.rig import simulated_rig_for_scene
from capture_agent.spool import Spool, SpoolFullError, upload_pending
from defocus_common.scene import read_scene
from tests.support.agent_helpers import BRACKET, textured_scene


def _digest(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest() for p in folder.rglob("*") if p.is_file()
    }


def _capture(spool: Spool, name: str = "desk"):
    camera, depth, settings = simulated_rig_for_scene(textured_scene(), 0.05, 0.8, BRACKET)
    return capture_scene(camera, depth, settings, spool, name)


def test_scene_lands_in_pending_complete(tmp_path):
    spool = Spool(tmp_path / "spool")
    report = _capture(spool)
    assert report.scene_dir.parent == spool.root / "pending"
    scene = read_scene(report.scene_dir)
    assert scene.info.id == report.scene_id and scene.realsense_depth_m is not None
    assert sorted(p.name for p in (report.scene_dir / "raw").iterdir()) == [
        "01_f22.dng", "02_f8.dng", "realsense_valid_count.npy"
    ]  # a posed simulated RealSense has no colour frame of its own  # fmt: skip
    assert spool.state().partial == [] and spool.new_id("desk") != report.scene_id


SLOW_CAPTURE = textwrap.dedent(
    """
    import sys
    from capture_agent.capture import capture_scene
    from capture_agent.sim.rig import simulated_rig_for_scene
    from capture_agent.spool import Spool
    from tests.support.agent_helpers import BRACKET, textured_scene

    camera, depth, settings = simulated_rig_for_scene(textured_scene(), 0.05, 0.8, BRACKET, latency_s=30.0)
    camera.latency_s = 0.0
    original = camera.capture
    def capture():
        shot = original()
        camera.latency_s = 30.0  # the second frame never comes: the agent is killed while waiting
        return shot
    camera.capture = capture
    capture_scene(camera, depth, settings, Spool(sys.argv[1]), "killed")
    """
)


def test_kill_between_frames_loses_nothing(tmp_path):
    spool = Spool(tmp_path / "spool")
    earlier = _capture(spool, "earlier")
    before = _digest(earlier.scene_dir)
    proc = subprocess.Popen([sys.executable, "-c", SLOW_CAPTURE, str(spool.root)], cwd=Path(__file__).parents[2])
    deadline = time.monotonic() + 60
    first = None
    while time.monotonic() < deadline and first is None:
        found = list((spool.root / ".partial").glob("*/raw/01_f22.dng"))
        first = found[0] if found else None
        time.sleep(0.05)
    assert first is not None, "the first frame never reached the spool"
    proc.send_signal(signal.SIGKILL)
    proc.wait(30)
    state = spool.state()
    assert [p.name for p in state.partial] == [first.parents[1].name]
    assert decode_raw(first.read_bytes(), (1.0, 1.0, 1.0)).rgb.shape == (48, 64, 3)  # complete, decodable
    assert _digest(earlier.scene_dir) == before and [p.name for p in state.pending] == [earlier.scene_id]
    again = _capture(spool, "killed")  # the agent comes back: a new id, the interrupted capture kept
    assert again.scene_id != first.parents[1].name and len(spool.state().pending) == 2
    assert spool.state().partial == state.partial


def test_full_disk_stops_before_anything_is_written(tmp_path, monkeypatch):
    spool = Spool(tmp_path / "spool")
    real = spool_module.shutil.disk_usage
    monkeypatch.setattr(spool_module.shutil, "disk_usage", lambda p: real(p)._replace(free=100 * 2**20))
    with pytest.raises(SpoolFullError, match=r"100 MiB free.*nothing was captured"):
        _capture(spool)
    assert spool.state().partial == [] and spool.state().pending == []


def test_upload_moves_only_acknowledged_scenes(tmp_path):
    spool = Spool(tmp_path / "spool")
    first, second = _capture(spool, "a"), _capture(spool, "b")
    calls = []

    def flaky_upload(path: Path) -> str:
        calls.append(path.name)
        if path.name == second.scene_id:
            raise ConnectionError("server went away")
        return "server-" + path.name

    with pytest.raises(ConnectionError):
        upload_pending(spool, flaky_upload)
    state = spool.state()
    assert [p.name for p in state.done] == [first.scene_id] and [p.name for p in state.pending] == [second.scene_id]
    receipt = (state.done[0] / "upload.json").read_text()
    assert f'"server_scene_id": "server-{first.scene_id}"' in receipt
    sent = upload_pending(spool, lambda p: "server-" + p.name)
    assert [p.name for p, _ in sent] == [second.scene_id] and spool.state().pending == []
    read_scene(spool.state().done[1])  # still a whole scene


def test_partial_folder_names_are_never_reused(tmp_path):
    spool = Spool(tmp_path / "spool")
    folder = spool.begin(spool.new_id("x"))
    assert spool.new_id("x") != folder.name
    with pytest.raises(FileExistsError):
        spool.begin(folder.name)
    assert os.listdir(folder) == ["raw"]
    assert Spool(tmp_path / "spool").new_id("weird name/../..").startswith("weird-name-")


def test_a_frame_that_will_not_decode_stops_the_bracket_and_keeps_the_raw_files(tmp_path):
    spool = Spool(tmp_path / "spool")
    camera, depth, settings = simulated_rig_for_scene(
        textured_scene(), 0.05, 0.8, BRACKET.__class__(100.0, (22.0, 8.0, 4.0), 22.0, 0.25, None)
    )
    real = camera.dng
    calls = []

    def broken_second(exposure):
        calls.append(exposure.f_number)
        data = real(exposure)
        return data[:300] if len(calls) == 2 else data  # the body delivers a truncated file

    camera.dng = broken_second
    with pytest.raises(RawFileError):
        capture_scene(camera, depth, settings, spool, "broken")
    (partial,) = spool.state().partial
    kept = sorted(p.name for p in (partial / "raw").iterdir())
    assert kept[:2] == ["01_f22.dng", "02_f8.dng"] and len(calls) <= 3  # stopped, nothing captured is lost
    assert spool.state().pending == []


def test_watching_uploader_retries_and_picks_up_new_scenes(tmp_path):
    import threading

    from capture_agent.spool import watch_spool

    spool = Spool(tmp_path / "spool")
    first = _capture(spool, "first")
    attempts: dict[str, int] = {}
    errors = []
    stop = threading.Event()

    def flaky(path: Path) -> str:
        attempts[path.name] = attempts.get(path.name, 0) + 1
        if attempts[path.name] == 1:
            raise ConnectionError("server restarting")
        return "srv-" + path.name

    def on_done(path: Path, scene_id: str) -> None:
        if len(spool.state().done) == 2:
            stop.set()

    watcher = threading.Thread(
        target=watch_spool, args=(spool, flaky, stop),
        kwargs={"interval_s": 0.05, "on_done": on_done, "on_error": lambda p, e: errors.append((p.name, str(e)))},
    )  # fmt: skip
    watcher.start()
    second = _capture(spool, "second")  # captured while the uploader runs
    watcher.join(30)
    assert not watcher.is_alive()
    assert sorted(p.name for p in spool.state().done) == sorted([first.scene_id, second.scene_id])
    assert attempts == {first.scene_id: 2, second.scene_id: 2} and (first.scene_id, "server restarting") in errors


def test_uploads_go_in_capture_order_and_a_folder_that_is_no_scene_is_skipped_not_blocking(tmp_path):
    spool = Spool(tmp_path / "spool")
    first, second = _capture(spool, "zzz-first"), _capture(spool, "aaa-second")
    (spool.root / "pending" / "broken").mkdir()  # no scene.json: sorts between the two by name
    calls, skipped = [], []

    def upload(path: Path) -> str:  # reads the folder as the client's encoder does
        calls.append(read_scene(path).info.id)
        return "server-" + path.name

    sent = upload_pending(spool, upload, None, lambda path, reason: skipped.append((path.name, reason)))
    assert calls == [first.scene_id, second.scene_id] and len(sent) == 2
    broken = spool.root / "pending" / "broken"
    assert skipped == [("broken", f"{broken} is not a scene directory: scene.json is missing")]
    assert [p.name for p in spool.state().pending] == ["broken"]  # kept, never dropped
    assert [p.name for p, _ in spool.uploaded()] == [first.scene_id, second.scene_id]  # by the receipts' times
