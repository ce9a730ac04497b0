"""The service attacked as a hostile or unlucky client would: through raw stubs, against real server
processes, with SIGKILL at the worst moments, a full disk, hostile strings and stalled streams."""

from __future__ import annotations

import json
import random
import shutil
import signal
import time

import grpc
import numpy as np
import pytest
import zstandard

from capture_agent.client import DepthClient, DepthServiceError, RetryPolicy
from defocus.v1 import depth_service_pb2 as pb
from defocus_common.ids import IdError, check_name
from defocus_common.solve_options import SolveOptions, SolveRequest
from tests.support.scenes import refined, slanted_plane, texture, write_test_scene
from tests.support.server_process import InProcessServer, ServerProcess, free_port
from tests.support.service_attack import (
    TOKENS,
    auth,
    chunks,
    code_of,
    encoded_scene,
    files_under,
    fill_disk,
    raw_stub,
    small_disk,
    upload,
    write_secret,
    write_tokens,
)

SHORT = refined(12)
LONG = refined(5000)


@pytest.fixture(scope="module")
def two_rigs(tmp_path_factory):
    """One server for two rigs; rig-b holds a secret scene and a partial upload."""
    root = tmp_path_factory.mktemp("two-rigs")
    tokens = write_tokens(root / "tokens.txt")
    with InProcessServer(root / "data", "--token-file", str(tokens), "--max-concurrent-uploads", "2") as server:
        yield server


def _running(client: DepthClient, job_id: str, iteration: int = 1) -> None:
    for event in client.watch(job_id):
        if (
            event.progress is not None
            and event.progress.stage == "iterations"
            and event.progress.iteration >= iteration
        ):
            return
    raise AssertionError(f"job {job_id} ended before iteration {iteration}")


def _final_state(client: DepthClient, job_id: str) -> int:
    return [e.status.state for e in client.watch(job_id)][-1]


# 1 ---------------------------------------------------------------------------------------------------


def test_a_rig_cannot_reach_another_rigs_scene_through_its_id(two_rigs, scene_dir, tmp_path):
    with raw_stub(two_rigs.target) as stub:
        manifest, arrays = encoded_scene(scene_dir, id="secretB")
        assert upload(stub, manifest, chunks(arrays), metadata=auth("rig-b")).scene_id == "secretB"
        data = two_rigs.data_dir.resolve()
        hostile = [
            "../rig-b/secretB",
            "..%2Frig-b%2FsecretB",
            str(data / "scenes" / "rig-b" / "secretB"),
            "rig-b/secretB",
            "./secretB",
            "secretB/",
            "secretB\x00",
        ]
        for scene_id in hostile:
            for call in (
                lambda s=scene_id: stub.QueryUpload(pb.QueryUploadRequest(scene_id=s), metadata=auth("rig-a")),
                lambda s=scene_id: stub.SubmitJob(pb.SubmitJobRequest(scene_id=s), metadata=auth("rig-a")),
            ):
                code, details = code_of(call)
                assert code == grpc.StatusCode.INVALID_ARGUMENT, (scene_id, code, details)
                assert str(data) not in details
        for call in (  # the right name, the wrong rig: not there
            lambda: stub.QueryUpload(pb.QueryUploadRequest(scene_id="secretB"), metadata=auth("rig-a")),
            lambda: stub.SubmitJob(pb.SubmitJobRequest(scene_id="secretB"), metadata=auth("rig-a")),
        ):
            assert code_of(call)[0] == grpc.StatusCode.NOT_FOUND
    with DepthClient(two_rigs.target, token=TOKENS["rig-b"]) as b:
        job = b.submit("secretB", SHORT)
        assert _final_state(b, job) == pb.JOB_STATE_FINISHED
        b.result(job, tmp_path / "out")
    with DepthClient(two_rigs.target, token=TOKENS["rig-a"], retry=RetryPolicy(attempts=1)) as a:
        with pytest.raises(DepthServiceError) as info:
            a.result(job, tmp_path / "stolen")
        assert info.value.code == grpc.StatusCode.PERMISSION_DENIED
    for path in (tmp_path / "out").iterdir():  # nothing of the server's file system in what the rig gets back
        assert str(two_rigs.data_dir.resolve()).encode() not in path.read_bytes(), path.name
        assert str(two_rigs.data_dir.parent).encode() not in path.read_bytes(), path.name


# 2 ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("bad", [".", "..", ".hidden", "-flag", "a/b", "/abs", "a" * 65, "", "é", "a b", "a\x00"])
def test_dot_ids_separators_and_bad_names_are_refused_and_destroy_nothing(two_rigs, scene_dir, bad):
    with raw_stub(two_rigs.target) as stub:
        manifest, arrays = encoded_scene(scene_dir, id="partial-b")
        half = arrays["aif.npy"].data[: len(arrays["aif.npy"].data) // 2]
        partial = [pb.UploadChunk(chunk=pb.ArrayChunk(name="aif.npy", offset=0, data=half))]
        code_of(lambda: upload(stub, manifest, partial, metadata=auth("rig-b")))  # incomplete: kept for a resume
        before = files_under(two_rigs.data_dir)
        hostile, _ = encoded_scene(scene_dir, id=bad)
        for rig in ("rig-a", "rig-b"):
            code, details = code_of(lambda r=rig: upload(stub, hostile, chunks(arrays), metadata=auth(r)))
            assert code == grpc.StatusCode.INVALID_ARGUMENT and "id must be 1–64 characters" in details, details
            for call in (
                lambda r=rig: stub.QueryUpload(pb.QueryUploadRequest(scene_id=bad), metadata=auth(r)),
                lambda r=rig: stub.SubmitJob(pb.SubmitJobRequest(scene_id=bad), metadata=auth(r)),
            ):
                assert code_of(call)[0] == grpc.StatusCode.INVALID_ARGUMENT
        assert files_under(two_rigs.data_dir) == before  # every rig's partial uploads, jobs and scenes still there
        held = stub.QueryUpload(pb.QueryUploadRequest(scene_id="partial-b"), metadata=auth("rig-b"))
        assert {a.name: a.received for a in held.arrays}["aif.npy"] == len(half)
        # The refused uploads returned their slots (the server allows two at once).
        for n in range(3):
            other, other_arrays = encoded_scene(scene_dir, id=f"after-{n}")
            code_of(lambda m=other, a=other_arrays: upload(stub, m, chunks(a, ("aif.npy",)), metadata=auth("rig-a")))


@pytest.mark.parametrize("rig", ["..", ".", "a/b", "-x", "jobs\x00"])
def test_the_token_file_refuses_bad_rig_names(tmp_path, rig, capsys):
    from depth_server.cli import main

    tokens = tmp_path / "tokens.txt"
    write_secret(tokens, f"{rig} {'t' * 20}\n")
    argv = ["serve", "--listen", "127.0.0.1:0", "--data-dir", str(tmp_path / "d"), "--token-file", str(tokens)]
    assert main(argv) == 2
    assert "the rig must be 1–64 characters" in capsys.readouterr().err


# 3, 4 and the retry cap ------------------------------------------------------------------------------


def test_a_kill_between_publishing_and_recording_leaves_the_job_finished(tmp_path, scene_dir):
    port = free_port()
    with ServerProcess(tmp_path / "data", port=port) as first, DepthClient(first.target) as client:
        job = client.submit(client.upload(scene_dir), SHORT)
        assert _final_state(client, job) == pb.JOB_STATE_FINISHED
        client.result(job, tmp_path / "first")
        first.kill(signal.SIGKILL)
    # The worker renames the result into place, then records the job finished. A kill between the two
    # leaves exactly this on disk: the result published, the record still running.
    records = tmp_path / "data" / "jobs"
    ended = records / "ended.jsonl"
    record = json.loads((records / f"{job}.json").read_text()) if (records / f"{job}.json").exists() else None
    if record is None:
        record = json.loads(ended.read_text().splitlines()[0])
        ended.unlink()
    record.update(state="running", finished_at=None, iteration=5)
    (records / f"{job}.json").write_text(json.dumps(record))
    with ServerProcess(tmp_path / "data", port=port) as second, DepthClient(second.target) as client:
        status = client.status(job)
        assert status.state == pb.JOB_STATE_FINISHED and status.attempts == 1 and not status.error
        client.result(job, tmp_path / "second")
    for name in ("depth.npy", "solve.json"):
        assert (tmp_path / "first" / name).read_bytes() == (tmp_path / "second" / name).read_bytes()


def test_random_kills_during_jobs_lose_nothing_and_change_no_result(tmp_path, scene_dir):
    port = free_port()
    rng = random.Random(7)
    reference = None
    trials, kills = 4, 0
    for trial in range(trials):
        server = ServerProcess(tmp_path / "data", port=port).start()
        with DepthClient(server.target) as client:
            job = client.submit(client.upload(scene_dir), SHORT)
            time.sleep(rng.uniform(0.0, 2.5))
        server.kill(signal.SIGKILL)
        kills += 1
        with ServerProcess(tmp_path / "data", port=port) as again, DepthClient(again.target) as client:
            assert _final_state(client, job) == pb.JOB_STATE_FINISHED, client.status(job)
            client.result(job, tmp_path / f"out-{trial}")
            jobs = list(client.jobs(page_size=2))
            assert len(jobs) == trial + 1 and len({j.job_id for j in jobs}) == trial + 1  # none lost, none twice
        depth = np.load(tmp_path / f"out-{trial}" / "depth.npy")
        reference = depth if reference is None else reference
        np.testing.assert_array_equal(depth, reference)
    assert kills == trials
    assert not list((tmp_path / "data" / "results").glob(".*")) and not list((tmp_path / "data" / "jobs").glob(".*"))


def test_an_acknowledged_cancel_survives_sigkill_and_sigterm(tmp_path, scene_dir):
    port = free_port()
    for sig in (signal.SIGKILL, signal.SIGKILL, signal.SIGTERM):
        server = ServerProcess(tmp_path / "data", port=port).start()
        with DepthClient(server.target) as client:
            job = client.submit(client.upload(scene_dir), LONG)
            _running(client, job)
            acknowledged = client.cancel(job)
            assert acknowledged.cancel_requested
        server.kill(sig)  # at once: the worker has not yet reached its next iteration
        with ServerProcess(tmp_path / "data", port=port) as again, DepthClient(again.target) as client:
            status = client.status(job)
            assert status.state == pb.JOB_STATE_CANCELLED, (sig, status)
            assert status.iteration < 5000


def test_a_job_that_keeps_stopping_the_server_fails_with_a_reason(tmp_path, scene_dir):
    port = free_port()
    job = None
    for _ in range(2):
        server = ServerProcess(tmp_path / "data", "--max-attempts", "2", port=port).start()
        with DepthClient(server.target) as client:
            job = job or client.submit(client.upload(scene_dir), LONG)
            _running(client, job)
        server.kill(signal.SIGKILL)
    with ServerProcess(tmp_path / "data", "--max-attempts", "2", port=port) as server, DepthClient(server.target) as c:
        status = c.status(job)
        assert status.state == pb.JOB_STATE_FAILED and status.attempts == 2
        assert "stopped during each of its 2 attempts" in status.error
        assert server.healthy()


# 5 ---------------------------------------------------------------------------------------------------


def test_a_full_disk_is_resource_exhausted_and_the_server_recovers_by_itself(tmp_path, scene_dir):
    with small_disk(tmp_path / "disk", 24) as disk:
        args = ("--min-free-bytes", "0", "--max-concurrent-uploads", "1")
        with ServerProcess(disk / "data", *args) as server, raw_stub(server.target) as stub:
            server.log_path = tmp_path / "server.log"
            manifest, arrays = encoded_scene(scene_dir)
            aif = arrays["aif.npy"].data
            first = [pb.UploadChunk(chunk=pb.ArrayChunk(name="aif.npy", offset=0, data=aif[:1000]))]
            assert code_of(lambda: upload(stub, manifest, first))[0] == grpc.StatusCode.FAILED_PRECONDITION
            filler = fill_disk(disk)
            rest = [pb.UploadChunk(chunk=pb.ArrayChunk(name="aif.npy", offset=1000, data=aif[1000:]))]
            code, details = code_of(lambda: upload(stub, manifest, rest + chunks(arrays, ("f8.npy",))))
            assert code == grpc.StatusCode.RESOURCE_EXHAUSTED and "data disk is full" in details, details
            assert str(disk) not in details
            code, details = code_of(lambda: upload(stub, *encoded_scene(scene_dir, id="other")[:1], []))
            assert code == grpc.StatusCode.RESOURCE_EXHAUSTED and ("disk" in details), details
            filler.unlink()
            with DepthClient(server.target) as client:  # the slot came back: one upload at a time is allowed
                assert client.upload(scene_dir) == "synthetic-1"
                job = client.submit(
                    "synthetic-1",
                    refined(400),
                )
                _running(client, job)
                filler = fill_disk(disk)  # the job cannot write its result, nor its record
                deadline = time.monotonic() + 120
                while server.healthy() and time.monotonic() < deadline:
                    time.sleep(0.2)
                assert not server.healthy()
                code, details = code_of(lambda: stub.SubmitJob(pb.SubmitJobRequest(scene_id="synthetic-1"), timeout=10))
                assert code == grpc.StatusCode.RESOURCE_EXHAUSTED and "data disk is full" in details, details
                filler.unlink()
                assert _final_state(client, job) == pb.JOB_STATE_FINISHED
                assert server.healthy()
                assert client.status(job).attempts == 2
                client.result(job, tmp_path / "out")


def test_slots_and_workers_survive_injected_write_errors(tmp_path, scene_dir, monkeypatch):
    """Where a real full disk cannot reach (the manifest write, a worker's record write), inject the error."""
    import errno

    from defocus_common.wire import Manifest
    from depth_server.service import jobs as jobs_module
    from depth_server.service import scenes as scenes_module
    from depth_server.service.executors import LocalExecutor
    from depth_server.service.jobs import JobQueue
    from depth_server.service.scenes import Limits, SceneStore

    full = OSError(errno.ENOSPC, "No space left on device")
    store = SceneStore(tmp_path / "data", Limits(max_concurrent_uploads=1, min_free_bytes=0))
    manifest = Manifest.from_proto(encoded_scene(scene_dir)[0])
    real_write = scenes_module.write_atomic
    monkeypatch.setattr(scenes_module, "write_atomic", lambda *a: (_ for _ in ()).throw(full))
    with pytest.raises(OSError) as info:
        store.begin("default", manifest)
    assert info.value is full
    monkeypatch.setattr(scenes_module, "write_atomic", real_write)
    _, upload = store.begin("default", manifest)
    with upload:  # the failed begin gave its slot back
        assert upload.scene_id == "synthetic-1"

    calls = {"n": 0}
    real_atomic = jobs_module.write_atomic

    def flaky(path, content):
        calls["n"] += 1
        if calls["n"] in (2, 3):  # the worker's "running" record, twice
            raise full
        real_atomic(path, content)

    monkeypatch.setattr(jobs_module, "write_atomic", flaky)
    ran = []
    runner = lambda *a: ran.append(a[0]) or a[1].mkdir() or True  # noqa: E731
    queue = JobQueue(tmp_path / "data", store, LocalExecutor(["cpu"], runner), retry_wait_s=0.05)
    monkeypatch.setattr(store, "require_scene", lambda rig, scene_id: tmp_path)
    record, _ = queue.submit("default", "synthetic-1", SolveRequest(SolveOptions(iterations=1)))
    queue.start()
    deadline = time.monotonic() + 30
    while queue.get("default", record.job_id).state != "finished" and time.monotonic() < deadline:
        time.sleep(0.05)
    queue.stop()
    assert queue.get("default", record.job_id).state == "finished" and len(ran) == 1
    assert queue.workers_alive() and queue.fault is None and calls["n"] >= 5


# 6 ---------------------------------------------------------------------------------------------------


def test_scene_limits_count_the_bytes_on_disk_and_the_rig_quota(tmp_path, scene_dir):
    manifest, arrays = encoded_scene(scene_dir)
    scene_bytes = sum(a.byte_length + a.encoded_length for a in manifest.arrays)
    tokens = write_tokens(tmp_path / "tokens.txt")
    args = ("--token-file", str(tokens), "--max-scene-bytes", "1000000", "--max-rig-bytes", str(scene_bytes * 3 // 2))
    with ServerProcess(tmp_path / "data", *args) as server, raw_stub(server.target) as stub:
        # Five frames of zeros: 200 MB decoded each, a few hundred bytes each encoded.
        doc = json.loads(manifest.scene_json)
        zeros = np.zeros((4000, 4000, 3), np.float32)
        frame = zstandard.ZstdCompressor(level=19).compress(zeros.tobytes())
        bomb = pb.SceneManifest()
        for n in range(5):
            m = bomb.arrays.add(
                name=f"z{n}.npy",
                dtype="<f4",
                shape=[4000, 4000, 3],
                byte_length=zeros.nbytes,
                sha256="0" * 64,
                codec=pb.CODEC_ZSTD,
                encoded_length=len(frame),
            )
            assert m.encoded_length < 100_000
        aif = doc["frames"][0]
        doc["frames"] = [
            dict(aif, file=f"z{n}.npy", role="aif" if n == 0 else "blurred", f_number=22 - n) for n in range(5)
        ]
        doc.pop("realsense")
        bomb.scene_json = json.dumps(doc)
        code, details = code_of(lambda: upload(stub, bomb, [], metadata=auth("rig-a")))
        assert code == grpc.StatusCode.RESOURCE_EXHAUSTED and "exceed --max-scene-bytes 1000000" in details, details
        many = pb.SceneManifest(scene_json=bomb.scene_json, arrays=[bomb.arrays[0]] * 20)
        code, details = code_of(lambda: upload(stub, many, [], metadata=auth("rig-a")))
        assert code == grpc.StatusCode.RESOURCE_EXHAUSTED and "exceed --max-arrays 16" in details, details
        # The quota: one scene fits, a second does not; the other rig still has its own.
        assert upload(stub, manifest, chunks(arrays), metadata=auth("rig-a")).scene_id == "synthetic-1"
        second, second_arrays = encoded_scene(scene_dir, id="second")
        code, details = code_of(lambda: upload(stub, second, chunks(second_arrays), metadata=auth("rig-a")))
        assert code == grpc.StatusCode.RESOURCE_EXHAUSTED and "--max-rig-bytes" in details, details
        assert upload(stub, second, chunks(second_arrays), metadata=auth("rig-b")).scene_id == "second"
    assert sum(p.stat().st_size for p in (tmp_path / "data").rglob("*") if p.is_file()) < 3 * scene_bytes


# 7, 8 ------------------------------------------------------------------------------------------------


def test_list_jobs_pages_a_long_history_and_start_up_compacts_it(tmp_path, scene_dir):
    data = tmp_path / "data"
    (data / "jobs").mkdir(parents=True)
    for n in range(2500):
        job_id = f"{n:032x}"
        record = {
            "job_id": job_id,
            "rig": "default",
            "scene_id": "synthetic-1",
            "options": {},
            "state": "finished",
            "created_at": 1.7e9 + n,
            "finished_at": 1.7e9 + n + 1,
            "attempts": 1,
        }
        (data / "jobs" / f"{job_id}.json").write_text(json.dumps(record))
    with ServerProcess(data) as server, raw_stub(server.target) as stub:
        assert not list((data / "jobs").glob("*.json")) and (data / "jobs" / "ended.jsonl").exists()
        seen, token = [], ""
        while True:
            reply = stub.ListJobs(pb.ListJobsRequest(page_size=1000, page_token=token), timeout=30)
            seen += [j.job_id for j in reply.jobs]
            token = reply.next_page_token
            if not token:
                break
        assert seen == [f"{n:032x}" for n in range(2500)]
        for bad in (
            pb.ListJobsRequest(page_size=1001),
            pb.ListJobsRequest(page_token="x" * 10_000),
            pb.ListJobsRequest(page_token="99999"),
            pb.ListJobsRequest(page_token="-1"),
        ):
            code, details = code_of(lambda b=bad: stub.ListJobs(b, timeout=10))
            assert code == grpc.StatusCode.INVALID_ARGUMENT and len(details) < 200, details
    with ServerProcess(data) as server, DepthClient(server.target) as client:  # the compacted history reads back
        assert len(list(client.jobs())) == 2500 and client.status(f"{7:032x}").state == pb.JOB_STATE_FINISHED


def test_crash_debris_is_cleared_at_start_and_nothing_else_is(tmp_path, scene_dir):
    data = tmp_path / "data"
    with ServerProcess(data) as server, DepthClient(server.target) as client:
        client.upload(scene_dir)
        job = client.submit("synthetic-1", SHORT)
        assert _final_state(client, job) == pb.JOB_STATE_FINISHED
        with raw_stub(server.target) as stub:  # a partial upload, to be kept
            manifest, arrays = encoded_scene(scene_dir, id="partial")
            code_of(
                lambda: upload(
                    stub,
                    manifest,
                    [pb.UploadChunk(chunk=pb.ArrayChunk(name="aif.npy", offset=0, data=arrays["aif.npy"].data[:500]))],
                )
            )
        server.kill(signal.SIGKILL)
    kept = files_under(data)
    # What kills at the worst moments leave: an upload folder whose scene was already published, a
    # half-written record, a result folder not yet renamed, an upload folder without its manifest.
    shutil.copytree(data / "scenes" / "default" / "synthetic-1", data / "uploads" / "default" / "synthetic-1" / "scene")
    (data / "uploads" / "default" / "synthetic-1" / "manifest.pb").write_bytes(b"x")
    (data / "jobs" / f".{job}.json.abc123.tmp").write_text("{")
    (data / "results" / f".{job}.tmp").mkdir()
    (data / "results" / f".{job}.tmp" / "depth.npy").write_bytes(b"partial")
    (data / "uploads" / "default" / "no-manifest").mkdir()
    with ServerProcess(data) as server, DepthClient(server.target) as client:
        assert files_under(data) - {".lock", "jobs/ended.jsonl"} == kept - {".lock", f"jobs/{job}.json"}
        assert client.held_bytes("partial")["aif.npy"] == 500
        client.result(job, tmp_path / "out")


# 9 ---------------------------------------------------------------------------------------------------


def _raw(target: str, method: str, payload: bytes, stream: bool = False):
    with grpc.insecure_channel(target) as channel:
        path = f"/defocus.v1.DepthService/{method}"
        if stream:
            call = channel.stream_unary(path, request_serializer=None, response_deserializer=None)
            return call(iter([payload]), timeout=10)
        return channel.unary_unary(path, request_serializer=None, response_deserializer=None)(payload, timeout=10)


def test_hostile_strings_get_invalid_argument_with_short_messages(tmp_path, scene_dir):
    with InProcessServer(tmp_path / "data") as server, raw_stub(server.target) as stub:
        long = "x" * 10_000
        for call in (
            lambda: stub.QueryUpload(pb.QueryUploadRequest(scene_id=long), timeout=10),
            lambda: stub.SubmitJob(pb.SubmitJobRequest(scene_id=long), timeout=10),
            lambda: stub.GetJob(pb.GetJobRequest(job_id=long), timeout=10),
            lambda: stub.CancelJob(pb.CancelJobRequest(job_id=long), timeout=10),
            lambda: list(stub.WatchJob(pb.WatchJobRequest(job_id=long), timeout=10)),
            lambda: list(stub.GetResult(pb.GetResultRequest(job_id=long), timeout=10)),
            lambda: upload(stub, encoded_scene(scene_dir, id=long)[0], []),
            lambda: upload(stub, encoded_scene(scene_dir, name=long * 200)[0], []),  # 2 MB of scene.json
            lambda: upload(stub, pb.SceneManifest(scene_json="[" * 100_000), []),
            lambda: upload(stub, pb.SceneManifest(scene_json='{"a":' * 100_000), []),
        ):
            code, details = code_of(call)
            assert code == grpc.StatusCode.INVALID_ARGUMENT, (code, details[:200])
            assert 0 < len(details) < 400 and str(server.data_dir.resolve()) not in details, details[:200]
        # A window the server would spend gigabytes on, and one that is not odd: refused by name and bound.
        for name, value, words in (("dfd_median_px", 2**32 - 1, "in [1, 161]"),
                                   ("dfd_median_px", 100_001, "in [1, 161]"), ("dfd_median_px", 42, "odd"),
                                   ("dfd_smooth_px", 2**32 - 1, "in [1, 481]"),
                                   ("dfd_polish_px", 2**32 - 1, "in [1, 241]")):  # fmt: skip
            options = pb.SolveOptions(**{name: value})
            code, details = code_of(lambda o=options: stub.SubmitJob(pb.SubmitJobRequest(scene_id="x", options=o)))
            assert code == grpc.StatusCode.INVALID_ARGUMENT and name in details and words in details, details
        # Strings that are not UTF-8, in a unary request and in the upload stream.
        for method, payload, stream in (
            ("QueryUpload", b"\x0a\x02\xff\xfe", False),
            ("GetJob", b"\x0a\x03\xc3\x28\x41", False),
            ("UploadScene", b"\x0a\x04\x0a\x02\xff\xfe", True),
        ):
            code, details = code_of(lambda m=method, p=payload, s=stream: _raw(server.target, m, p, s))
            assert code == grpc.StatusCode.INVALID_ARGUMENT and "not a valid" in details, (method, code, details)
        assert server.healthy()


def _valid_name(value: str) -> bool:
    try:
        check_name(value, "x")
    except IdError:
        return False
    return True


OPTION_FIELDS = ("prior", "psf", "side", "dfd_coarse_to_fine")  # string solve options, each with its choices
STRING_FIELDS = ("scene_id", "job_id", "page_token", *OPTION_FIELDS, "scene_json_id", "array_name", "dtype")


def test_fuzzed_string_fields_of_every_request(tmp_path, scene_dir):
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    tokens = write_tokens(tmp_path / "tokens.txt")
    outside_before = files_under(tmp_path)
    allowed = {
        grpc.StatusCode.INVALID_ARGUMENT,
        grpc.StatusCode.NOT_FOUND,
        grpc.StatusCode.PERMISSION_DENIED,
        grpc.StatusCode.UNAUTHENTICATED,
    }
    tried = []
    with InProcessServer(tmp_path / "data", "--token-file", str(tokens)) as server, raw_stub(server.target) as stub:
        manifest, arrays = encoded_scene(scene_dir)
        assert upload(stub, manifest, chunks(arrays), metadata=auth("rig-a")).scene_id == "synthetic-1"
        hostile = st.one_of(
            st.text(max_size=80),
            st.text(alphabet="./\\\x00-_~%$ ", max_size=12),
            st.sampled_from(
                [
                    "..",
                    ".",
                    "../rig-b",
                    "/etc/passwd",
                    "jobs",
                    "uploads",
                    "synthetic-1/../x",
                    "a" * 65,
                    str(server.data_dir.resolve()),
                    "\u202e",
                    "0" * 31,
                    "g" * 32,
                ]
            ),
            st.text(min_size=1000, max_size=20_000),
        )

        @settings(max_examples=300, deadline=None, suppress_health_check=list(HealthCheck))
        @given(field=st.sampled_from(STRING_FIELDS), value=hostile, rig=st.sampled_from(["rig-a", "rig-b"]))
        def case(field, value, rig):
            md = auth(rig)
            if field == "scene_id":
                calls = [
                    lambda: stub.QueryUpload(pb.QueryUploadRequest(scene_id=value), metadata=md, timeout=10),
                    lambda: stub.SubmitJob(pb.SubmitJobRequest(scene_id=value), metadata=md, timeout=10),
                ]
            elif field == "job_id":
                calls = [
                    lambda: stub.GetJob(pb.GetJobRequest(job_id=value), metadata=md, timeout=10),
                    lambda: stub.CancelJob(pb.CancelJobRequest(job_id=value), metadata=md, timeout=10),
                    lambda: list(stub.WatchJob(pb.WatchJobRequest(job_id=value), metadata=md, timeout=10)),
                    lambda: list(stub.GetResult(pb.GetResultRequest(job_id=value), metadata=md, timeout=10)),
                ]
            elif field == "page_token":
                calls = [lambda: stub.ListJobs(pb.ListJobsRequest(page_token=value), metadata=md, timeout=10)]
            elif field in OPTION_FIELDS:
                options = pb.SolveOptions(**{field: value})
                calls = [
                    lambda: stub.SubmitJob(
                        pb.SubmitJobRequest(scene_id="synthetic-1", options=options), metadata=md, timeout=10
                    )
                ]
            else:
                bad = pb.SceneManifest()
                bad.CopyFrom(manifest)
                if field == "scene_json_id":
                    bad.scene_json = json.dumps(dict(json.loads(manifest.scene_json), id=value))
                elif field == "array_name":
                    bad.arrays[0].name = value
                else:
                    bad.arrays[0].dtype = value
                calls = [lambda: upload(stub, bad, chunks(arrays, ("f8.npy",)), metadata=md)]
            for call in calls:
                tried.append(field)
                try:
                    call()
                except grpc.RpcError as error:
                    code, details = error.code(), error.details() or ""
                    ok = code in allowed or (field == "scene_json_id" and code == grpc.StatusCode.FAILED_PRECONDITION)
                    assert ok, (field, value[:80], code, details[:200])
                    assert 0 < len(details) < 1100 and str(server.data_dir.resolve()) not in details
                else:  # only a valid value may succeed: a name the rig has used, a known option, a page of its jobs
                    assert field in (*OPTION_FIELDS, "page_token") or _valid_name(value), (field, value)

        case()
        assert server.healthy()
    assert files_under(tmp_path) - outside_before <= {p for p in files_under(tmp_path) if p.startswith("data")} | {
        "data.log"
    }
    assert {p.name for p in (tmp_path / "data").iterdir()} <= {".lock", "scenes", "uploads", "jobs", "results"}
    for folder in (tmp_path / "data" / "scenes").glob("*/*"):
        assert folder.parent.name in TOKENS and folder.name[0].isalnum(), folder
    assert len(tried) >= 150


# 10 --------------------------------------------------------------------------------------------------


def test_a_server_frozen_mid_call_fails_uploads_and_watches_in_bounded_time(tmp_path, scene_dir):
    big = write_test_scene(tmp_path / "big", texture(480, 640), slanted_plane(480, 640, 1.6, 2.4), f_numbers=(8.0,))
    doc = json.loads((big / "scene.json").read_text())
    (big / "scene.json").write_text(json.dumps(dict(doc, id="big")))
    with ServerProcess(tmp_path / "data") as server:
        frozen_at = []

        def freeze(*_):
            if not frozen_at:
                server.proc.send_signal(signal.SIGSTOP)
                frozen_at.append(time.monotonic())

        with DepthClient(server.target, keepalive_s=1.0, timeout_s=5.0, retry=RetryPolicy(attempts=1)) as client:
            job = client.submit(client.upload(scene_dir), LONG)
            try:
                with pytest.raises(DepthServiceError) as info:
                    client.upload(big, progress=freeze)  # frozen after the first chunk went
                assert info.value.code == grpc.StatusCode.UNAVAILABLE, info.value
                assert time.monotonic() - frozen_at[0] < 10
            finally:
                server.proc.send_signal(signal.SIGCONT)
        frozen_at.clear()
        with DepthClient(server.target, keepalive_s=1.0, timeout_s=5.0, retry=RetryPolicy(attempts=1)) as client:
            try:
                with pytest.raises(DepthServiceError) as info:
                    for event in client.watch(job):
                        if (
                            event.progress is not None
                            and event.progress.stage == "iterations"
                            and event.progress.iteration >= 2
                        ):
                            freeze()
                assert info.value.code == grpc.StatusCode.UNAVAILABLE, info.value
                assert time.monotonic() - frozen_at[0] < 10
            finally:
                server.proc.send_signal(signal.SIGCONT)
        assert server.healthy()


def test_idle_upload_streams_are_closed_and_free_their_slot(tmp_path, scene_dir):
    args = ("--stream-idle-s", "1", "--max-concurrent-uploads", "1")
    with ServerProcess(tmp_path / "data", *args) as server, raw_stub(server.target) as stub:
        manifest, arrays = encoded_scene(scene_dir)

        def stalled():
            yield pb.UploadChunk(manifest=manifest)
            yield chunks(arrays, ("aif.npy",))[0]
            time.sleep(4)

        start = time.monotonic()
        code, details = code_of(lambda: stub.UploadScene(stalled(), timeout=30))
        assert code == grpc.StatusCode.DEADLINE_EXCEEDED and "--stream-idle-s" in details, details
        assert time.monotonic() - start < 4.5
        with DepthClient(server.target) as client:  # the slot is free again, and what arrived was kept
            assert client.held_bytes("synthetic-1")["aif.npy"] == len(arrays["aif.npy"].data)
            assert client.upload(scene_dir) == "synthetic-1"


# fair shares -----------------------------------------------------------------------------------------


def test_a_rig_dripping_on_every_stream_cannot_starve_another(tmp_path, scene_dir):
    import threading

    tokens = write_tokens(tmp_path / "tokens.txt")
    with InProcessServer(tmp_path / "data", "--token-file", str(tokens)) as server, raw_stub(server.target) as stub:
        with DepthClient(server.target, token=TOKENS["rig-b"]) as b:
            started = time.monotonic()
            assert b.upload(scene_dir) == "synthetic-1"
            alone_s = time.monotonic() - started
        release = threading.Event()
        outcomes: list[tuple[grpc.StatusCode, str]] = []

        def drip(n: int) -> None:
            manifest, arrays = encoded_scene(scene_dir, id=f"drip-{n}")

            def messages():
                yield pb.UploadChunk(manifest=manifest)
                first = chunks(arrays, ("aif.npy",))[0]
                for offset in range(0, 40):  # one byte every 0.1 s: never silent, never done
                    if release.wait(0.1):
                        return
                    yield pb.UploadChunk(
                        chunk=pb.ArrayChunk(name="aif.npy", offset=offset, data=first.chunk.data[offset : offset + 1])
                    )

            try:
                stub.UploadScene(messages(), metadata=auth("rig-a"), timeout=30)
                outcomes.append((grpc.StatusCode.OK, ""))
            except grpc.RpcError as error:  # refused a slot, or (holding one) left incomplete at the release
                outcomes.append((error.code(), error.details() or ""))

        drippers = [threading.Thread(target=drip, args=(n,)) for n in range(8)]
        for thread in drippers:
            thread.start()
        time.sleep(0.5)  # every dripper has asked for its slot
        with DepthClient(server.target, token=TOKENS["rig-b"]) as b:
            started = time.monotonic()
            assert b.upload(encoded_scene_dir(scene_dir, tmp_path / "other")) == "other"
            shared_s = time.monotonic() - started
        release.set()
        for thread in drippers:
            thread.join(30)
    refused = [details for code, details in outcomes if code == grpc.StatusCode.RESOURCE_EXHAUSTED]
    assert len(refused) == 6 and all("--max-rig-uploads 2" in d for d in refused), outcomes
    print(f"rig-b's upload: alone {alone_s:.2f} s, beside rig-a's 8 dripping streams {shared_s:.2f} s")
    assert shared_s < 2 * alone_s + 0.5, (shared_s, alone_s)


def encoded_scene_dir(scene_dir, out):
    """A copy of ``scene_dir`` under another id (``out``'s name)."""
    import shutil as _shutil

    _shutil.copytree(scene_dir, out)
    doc = json.loads((out / "scene.json").read_text())
    doc["id"] = out.name
    (out / "scene.json").write_text(json.dumps(doc))
    return out


def test_a_stream_below_the_rate_floor_is_closed_and_a_fast_one_is_not(monkeypatch):
    from depth_server.service import servicer
    from depth_server.service.errors import DeadlineExceeded

    clock = [0.0]
    monkeypatch.setattr(servicer.time, "monotonic", lambda: clock[0])
    fast = servicer.RateFloor(1000, window_s=30)
    for _ in range(100):  # 100 kB over 60 s
        clock[0] += 0.6
        fast.add(1000)
    slow = servicer.RateFloor(1000, window_s=30)
    with pytest.raises(DeadlineExceeded, match="below --min-upload-bytes-per-s 1000: it was closed; what arrived"):
        for _ in range(100):  # one byte every 4 s
            clock[0] += 4
            slow.add(1)
    assert clock[0] == pytest.approx(60 + 32)  # closed at the first look past the window


def test_a_rigs_share_is_a_quarter_of_the_queue_by_default_and_above_the_queue_is_refused(tmp_path, capsys):
    from depth_server.cli import build_parser, main, serve_config
    from depth_server.service.server import rig_share

    def share(*flags: str, rigs: int = 2) -> int | None:
        tokens = {f"token-{n:016d}": f"rig-{n}" for n in range(rigs)}
        return rig_share(serve_config(build_parser().parse_args(["serve", *flags])), tokens)

    assert share() == 16 and share("--max-queue", "8") == 2 and share("--max-queue", "8", "--max-rig-queue", "8") == 8
    assert share("--max-queue", "8", rigs=1) is None and share(rigs=0) is None  # one rig: the whole queue is its
    argv = ["serve", "--listen", "127.0.0.1:0", "--data-dir", str(tmp_path / "d"), "--max-queue", "8"]
    assert main([*argv, "--max-rig-queue", "16"]) == 2
    assert "--max-rig-queue 16 is above --max-queue 8: one rig could fill the whole queue" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


def test_results_count_in_the_rigs_quota_and_each_rig_has_its_share_of_the_queue(tmp_path, scene_dir):
    manifest, _ = encoded_scene(scene_dir)
    scene_bytes = sum(a.byte_length + a.encoded_length for a in manifest.arrays)
    tokens = write_tokens(tmp_path / "tokens.txt")
    args = ("--token-file", str(tokens), "--max-rig-bytes", str(scene_bytes * 3), "--max-rig-queue", "1")
    with InProcessServer(tmp_path / "data", *args) as server:
        with DepthClient(server.target, token=TOKENS["rig-a"], retry=RetryPolicy(attempts=1)) as a:
            a.upload(scene_dir)
            first = a.submit("synthetic-1", LONG)
            with pytest.raises(DepthServiceError) as info:  # one job is rig-a's share here
                a.submit("synthetic-1", SHORT)
            assert info.value.code == grpc.StatusCode.RESOURCE_EXHAUSTED and "--max-rig-queue 1" in str(info.value)
            with DepthClient(server.target, token=TOKENS["rig-b"]) as b:  # rig-b's share is its own
                b.upload(scene_dir)
                theirs = b.submit("synthetic-1", SHORT)
                a.cancel(first)
                assert _final_state(a, first) == pb.JOB_STATE_CANCELLED
                assert _final_state(b, theirs) == pb.JOB_STATE_FINISHED
            done = a.submit("synthetic-1", SHORT)
            assert _final_state(a, done) == pb.JOB_STATE_FINISHED
            result_bytes = sum(p.stat().st_size for p in (server.data_dir / "results" / done).iterdir())
            held = scene_bytes + result_bytes
            with pytest.raises(DepthServiceError) as info:  # scenes and results together are over the quota
                for _ in range(8):
                    _final_state(a, a.submit("synthetic-1", SHORT))
            assert info.value.code == grpc.StatusCode.RESOURCE_EXHAUSTED, info.value
            assert "bytes of scenes and results; a result needs" in str(info.value), info.value
            assert held < scene_bytes * 3


def test_two_authorization_headers_are_refused_even_when_one_is_valid(two_rigs):
    with raw_stub(two_rigs.target) as stub:
        both = (("authorization", f"Bearer {TOKENS['rig-a']}"), ("authorization", f"Bearer {TOKENS['rig-b']}"))
        for metadata in (both, both[::-1], (both[0], ("authorization", "Bearer wrong"))):
            code, details = code_of(lambda m=metadata: stub.ListJobs(pb.ListJobsRequest(), metadata=m))
            assert code == grpc.StatusCode.UNAUTHENTICATED, (code, details)
            assert "2 authorization headers: send exactly one" in details
        stub.ListJobs(pb.ListJobsRequest(), metadata=both[:1])  # one header: served
