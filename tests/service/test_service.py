"""The gRPC service end to end on loopback: real server processes, the real client, real faults."""

import hashlib
import json
import signal
import threading
import time

import grpc
import numpy as np
import pytest
import zstandard

from capture_agent.cli import main as capture_agent_main
from capture_agent.client import DepthClient, DepthServiceError, RetryPolicy, TlsMismatch
from defocus.v1 import depth_service_pb2 as pb
from defocus.v1 import depth_service_pb2_grpc as pb_grpc
from defocus_common.solve_options import ITERATIONS_STAGE, SolveOptions, SolveRequest
from defocus_common.wire import encode_array
from depth_server.cli import main as depth_server_main
from tests.support.scenes import refined
from tests.support.server_process import InProcessServer, ServerProcess, free_port
from tests.support.service_attack import write_secret

REQUEST = SolveRequest(SolveOptions(iterations=25, dfd_refine=True))  # the same as the local CLI below


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with InProcessServer(tmp_path_factory.mktemp("srv") / "data", "--max-array-bytes", "200000") as process:
        yield process


@pytest.fixture
def stub(server):
    with grpc.insecure_channel(server.target) as channel:
        yield pb_grpc.DepthServiceStub(channel)


def _encoded(scene_dir):
    scene_json = (scene_dir / "scene.json").read_text()
    doc = json.loads(scene_json)
    names = [f["file"] for f in doc["frames"]] + [doc["realsense"]["file"]]
    arrays = {n: encode_array(n, np.load(scene_dir / n)) for n in names}
    return scene_json, arrays


def _manifest(scene_json, arrays, **changes):
    doc = json.loads(scene_json)
    doc.update(changes)
    return pb.SceneManifest(scene_json=json.dumps(doc), arrays=[a.manifest.to_proto() for a in arrays.values()])


def _chunks(arrays, skip=()):
    for name, array in arrays.items():
        if name not in skip:
            yield pb.UploadChunk(chunk=pb.ArrayChunk(name=name, offset=0, data=array.data))


def _upload(stub, manifest, chunks):
    return stub.UploadScene(iter([pb.UploadChunk(manifest=manifest), *chunks]), timeout=30)


def _code(call):
    with pytest.raises(grpc.RpcError) as info:
        call()
    return info.value.code(), info.value.details()


def test_solve_through_the_service_equals_the_offline_solve(server, scene_dir, tmp_path):
    with DepthClient(server.target) as client:
        events = []
        client.solve(scene_dir, tmp_path / "remote", REQUEST, progress=events.append)
        sent = client.bytes_sent
        assert sent > 0
        assert client.upload(scene_dir) == "synthetic-1"  # held already: acknowledged, nothing re-sent
        assert client.bytes_sent == sent
    stages = [(e.progress.stage, e.progress.iteration, e.progress.iterations) for e in events if e.progress is not None]
    volume = [s for s in stages if s[0] == "cost volume"]
    n = volume[-1][2]
    assert volume == [("cost volume", k, n) for k in range(1, n + 1)]  # every hypothesis, then the iterations
    refinement = stages[len(volume) :]
    assert refinement and all(s[0] == "iterations" and s[2] == 25 for s in refinement)
    running = [e.status for e in events if e.status.state == pb.JOB_STATE_RUNNING and e.status.stage]
    assert {s.stage for s in running} == {"cost volume", "iterations"} and {s.iterations for s in running} == {25}
    assert events[-1].status.state == pb.JOB_STATE_FINISHED and not events[-1].status.stage
    local = ["solve", str(scene_dir), "-o", str(tmp_path / "local"), "--iterations", "25", "--dfd-refine"]
    assert depth_server_main(local) == 0
    for name in ("depth.npy", "confidence.npy", "metrics.json"):
        assert (tmp_path / "remote" / name).read_bytes() == (tmp_path / "local" / name).read_bytes(), name
    remote = json.loads((tmp_path / "remote" / "solve.json").read_text())
    local = json.loads((tmp_path / "local" / "solve.json").read_text())
    assert remote["loss_history"] == local["loss_history"] and remote["options"] == local["options"]


def test_a_job_of_the_weight_free_depth_counts_the_iterations_it_will_run(server, scene_dir, tmp_path):
    """Without --dfd-refine the cost volume is the answer: the job's record says 0 iterations, not the option's
    200, and its progress is the cost volume's hypotheses."""
    with DepthClient(server.target) as client:
        job = client.submit(client.upload(scene_dir), SolveRequest())
        events = list(client.watch(job))
    assert {e.status.iterations for e in events} == {0}
    assert {e.progress.stage for e in events if e.progress is not None} == {"cost volume"}
    assert all(e.progress.loss is None for e in events if e.progress is not None)


def test_bad_uploads_get_precise_codes_and_the_server_keeps_serving(server, stub, scene_dir):
    scene_json, arrays = _encoded(scene_dir)
    bad = pb.UploadChunk(chunk=pb.ArrayChunk(name="aif.npy", offset=0, data=b"x"))
    assert _code(lambda: stub.UploadScene(iter([bad]), timeout=30))[0] == grpc.StatusCode.INVALID_ARGUMENT
    broken = pb.SceneManifest(scene_json="{not json", arrays=[a.manifest.to_proto() for a in arrays.values()])
    code, details = _code(lambda: _upload(stub, broken, []))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "scene_json is not valid JSON" in details
    wrong = _manifest(scene_json, arrays, id="wrong-dtype")
    wrong.arrays[0].dtype = "<f8"
    code, details = _code(lambda: _upload(stub, wrong, []))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "array aif.npy: dtype must be one of" in details
    big = _manifest(scene_json, arrays, id="too-big")
    big.arrays[0].shape[:] = [400, 400, 3]
    big.arrays[0].byte_length = 400 * 400 * 3 * 4
    code, details = _code(lambda: _upload(stub, big, []))
    assert code == grpc.StatusCode.RESOURCE_EXHAUSTED and "exceed --max-array-bytes 200000" in details
    missing = _manifest(scene_json, arrays, id="missing-array")
    del missing.arrays[1]
    code, details = _code(lambda: _upload(stub, missing, []))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "have no array" in details
    assert server.healthy()


def test_corrupted_chunk_is_refused_and_a_clean_resend_is_accepted(stub, scene_dir):
    scene_json, arrays = _encoded(scene_dir)
    manifest = _manifest(scene_json, arrays, id="corrupt-1")
    damaged = dict(arrays)
    data = bytearray(arrays["f8.npy"].data)
    data[len(data) // 2] ^= 0xFF
    damaged["f8.npy"] = type(arrays["f8.npy"])(arrays["f8.npy"].manifest, bytes(data))
    code, details = _code(lambda: _upload(stub, manifest, list(_chunks(damaged))))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "array f8.npy" in details
    progress = {a.name: a.received for a in stub.QueryUpload(pb.QueryUploadRequest(scene_id="corrupt-1")).arrays}
    assert progress["f8.npy"] == 0 and progress["aif.npy"] == len(arrays["aif.npy"].data)  # only f8 must go again
    reply = _upload(stub, manifest, [c for c in _chunks(arrays) if c.chunk.name == "f8.npy"])
    assert reply.scene_id == "corrupt-1" and reply.bytes_received == len(arrays["f8.npy"].data)


def test_truncated_upload_and_gaps_are_refused_and_resumable(stub, scene_dir):
    scene_json, arrays = _encoded(scene_dir)
    manifest = _manifest(scene_json, arrays, id="truncated-1")
    half = arrays["aif.npy"].data[: len(arrays["aif.npy"].data) // 2]
    partial = [pb.UploadChunk(chunk=pb.ArrayChunk(name="aif.npy", offset=0, data=half))]
    code, details = _code(lambda: _upload(stub, manifest, partial))
    assert code == grpc.StatusCode.FAILED_PRECONDITION and f"aif.npy has {len(half)} of" in details
    gap = [pb.UploadChunk(chunk=pb.ArrayChunk(name="f8.npy", offset=10, data=b"abc"))]
    code, details = _code(lambda: _upload(stub, manifest, gap))
    assert code == grpc.StatusCode.FAILED_PRECONDITION and "only 0 bytes are held" in details
    rest = [
        pb.UploadChunk(chunk=pb.ArrayChunk(name="aif.npy", offset=len(half), data=arrays["aif.npy"].data[len(half) :]))
    ]
    reply = _upload(stub, manifest, rest + list(_chunks(arrays, skip=("aif.npy",))))
    assert reply.scene_id == "truncated-1"


def test_zstd_bomb_fails_fast(stub, scene_dir):
    scene_json, arrays = _encoded(scene_dir)
    bomb_raw = bytes(200_000_000)  # 200 MB of zeros declared as a 36 KB frame
    bomb = zstandard.ZstdCompressor(level=19).compress(bomb_raw)
    manifest = _manifest(scene_json, arrays, id="bomb-1")
    m = manifest.arrays[0]
    m.encoded_length = len(bomb)
    m.sha256 = hashlib.sha256(bomb_raw[: m.byte_length]).hexdigest()
    chunks = [pb.UploadChunk(chunk=pb.ArrayChunk(name=m.name, offset=0, data=bomb))]
    start = time.monotonic()
    code, details = _code(lambda: _upload(stub, manifest, chunks + list(_chunks(arrays, skip=(m.name,)))))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "decodes past its declared byte_length" in details
    assert time.monotonic() - start < 10


def test_unknown_ids_and_unfinished_results(stub, server, scene_dir):
    unknown = "0" * 32
    for job_id, expected in ((unknown, grpc.StatusCode.NOT_FOUND), ("nope", grpc.StatusCode.INVALID_ARGUMENT)):
        for call in (
            lambda j=job_id: stub.CancelJob(pb.CancelJobRequest(job_id=j)),
            lambda j=job_id: stub.GetJob(pb.GetJobRequest(job_id=j)),
            lambda j=job_id: list(stub.WatchJob(pb.WatchJobRequest(job_id=j))),
            lambda j=job_id: list(stub.GetResult(pb.GetResultRequest(job_id=j))),
        ):
            assert _code(call)[0] == expected
    for call in (
        lambda: stub.QueryUpload(pb.QueryUploadRequest(scene_id="never-sent")),
        lambda: stub.SubmitJob(pb.SubmitJobRequest(scene_id="never-sent")),
    ):
        assert _code(call)[0] == grpc.StatusCode.NOT_FOUND
    with DepthClient(server.target) as client:
        scene_id = client.upload(scene_dir)
    bad = pb.SubmitJobRequest(scene_id=scene_id, options=pb.SolveOptions(s_min=3.0, s_max=2.0))
    code, details = _code(lambda: stub.SubmitJob(bad))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "s_min must be < s_max" in details
    mg = pb.SubmitJobRequest(scene_id=scene_id, options=pb.SolveOptions(prior="marigold-lcm"))
    code, details = _code(lambda: stub.SubmitJob(mg))
    assert code == grpc.StatusCode.FAILED_PRECONDITION and "no Marigold-LCM weights" in details
    assert server.healthy()


def test_tokens_separate_rigs(tmp_path, scene_dir):
    tokens = tmp_path / "tokens.txt"
    write_secret(tokens, "# rig token\nrig-a aaaaaaaaaaaaaaaaaaaa\nrig-b bbbbbbbbbbbbbbbbbbbb\n")
    with InProcessServer(tmp_path / "data", "--token-file", str(tokens)) as server:
        assert server.healthy()  # health checking needs no token
        with grpc.insecure_channel(server.target) as channel:
            stub = pb_grpc.DepthServiceStub(channel)
            code, details = _code(lambda: stub.ListJobs(pb.ListJobsRequest()))
            assert code == grpc.StatusCode.UNAUTHENTICATED and "bearer token" in details
            wrong = (("authorization", "Bearer cccccccccccccccccccc"),)
            assert (
                _code(lambda: stub.ListJobs(pb.ListJobsRequest(), metadata=wrong))[0] == grpc.StatusCode.UNAUTHENTICATED
            )
        with (
            DepthClient(server.target, token="aaaaaaaaaaaaaaaaaaaa") as a,
            DepthClient(server.target, token="bbbbbbbbbbbbbbbbbbbb") as b,
        ):
            job = a.submit(a.upload(scene_dir), REQUEST)
            with pytest.raises(DepthServiceError) as info:
                b.cancel(job)
            assert info.value.code == grpc.StatusCode.PERMISSION_DENIED
            with pytest.raises(DepthServiceError) as info:
                b.submit("synthetic-1", REQUEST)  # rig b holds no such scene
            assert info.value.code == grpc.StatusCode.NOT_FOUND
            assert [e.status.state for e in a.watch(job)][-1] == pb.JOB_STATE_FINISHED


def test_upload_resumes_after_the_server_is_killed(tmp_path, scene_dir):
    scene_json, arrays = _encoded(scene_dir)
    manifest = pb.SceneManifest(scene_json=scene_json, arrays=[a.manifest.to_proto() for a in arrays.values()])
    port = free_port()
    first = ServerProcess(tmp_path / "data", port=port).start()
    with grpc.insecure_channel(first.target) as channel:
        stub = pb_grpc.DepthServiceStub(channel)
        aif = arrays["aif.npy"].data
        sent = aif[: len(aif) // 2]
        with pytest.raises(grpc.RpcError):
            _upload(stub, manifest, [pb.UploadChunk(chunk=pb.ArrayChunk(name="aif.npy", offset=0, data=sent))])
    first.kill(signal.SIGKILL)
    with ServerProcess(tmp_path / "data", port=port) as second, DepthClient(second.target) as client:
        assert client.held_bytes("synthetic-1") == {"aif.npy": len(sent), "f8.npy": 0, "realsense_depth.npy": 0}
        assert client.upload(scene_dir) == "synthetic-1"
        total = sum(len(a.data) for a in arrays.values())
        assert client.bytes_sent == total - len(sent)  # nothing acknowledged went twice


def _submit_and_watch_until(client: DepthClient, scene_dir, request, *, iteration: int) -> str:
    """Upload the scene, submit ``request`` and watch the job until its optimiser has run ``iteration`` iterations
    (the moment to kill the server in); the job's id."""
    job = client.submit(client.upload(scene_dir), request)
    for event in client.watch(job):
        if (
            event.progress is not None
            and event.progress.stage == ITERATIONS_STAGE
            and event.progress.iteration >= iteration
        ):
            break
    return job


def test_job_survives_a_killed_server_and_client_waits_for_a_late_one(tmp_path, scene_dir):
    port = free_port()
    first = ServerProcess(tmp_path / "data", port=port).start()
    with DepthClient(first.target) as client:
        job = _submit_and_watch_until(client, scene_dir, refined(400), iteration=3)
    first.kill(signal.SIGKILL)
    record = json.loads((tmp_path / "data" / "jobs" / f"{job}.json").read_text())
    assert record["state"] == "running"
    # The client starts before the server: its bounded retries carry it over the gap.
    result = {}

    def late_client():
        with DepthClient(f"127.0.0.1:{port}", retry=RetryPolicy(attempts=12, first_delay_s=0.5)) as c:
            result["events"] = [e.status.state for e in c.watch(job)]
            result["jobs"] = c._call(lambda: c.stub.ListJobs(pb.ListJobsRequest(), timeout=10)).jobs

    thread = threading.Thread(target=late_client)
    thread.start()
    time.sleep(1.0)
    with ServerProcess(tmp_path / "data", port=port):
        thread.join(120)
        assert result["events"][-1] == pb.JOB_STATE_FINISHED
        assert [j.job_id for j in result["jobs"]] == [job]  # neither lost nor duplicated
    record = json.loads((tmp_path / "data" / "jobs" / f"{job}.json").read_text())
    assert record["state"] == "finished" and record["attempts"] == 2


def test_sigterm_stops_gracefully_and_the_job_resumes(tmp_path, scene_dir):
    server = ServerProcess(tmp_path / "data").start()
    with DepthClient(server.target) as client:
        job = _submit_and_watch_until(client, scene_dir, refined(400), iteration=2)
    assert server.kill(signal.SIGTERM) == 0
    record = json.loads((tmp_path / "data" / "jobs" / f"{job}.json").read_text())
    assert record["state"] == "queued"
    with ServerProcess(tmp_path / "data") as again, DepthClient(again.target) as client:
        assert [e.status.state for e in client.watch(job)][-1] == pb.JOB_STATE_FINISHED
        client.result(job, tmp_path / "out")
    assert (tmp_path / "out" / "depth.npy").exists()


ALLOWED = {
    grpc.StatusCode.INVALID_ARGUMENT,
    grpc.StatusCode.FAILED_PRECONDITION,
    grpc.StatusCode.RESOURCE_EXHAUSTED,
    grpc.StatusCode.ALREADY_EXISTS,
    grpc.StatusCode.NOT_FOUND,
}


def test_fuzzed_manifests_and_chunks_get_clean_refusals(server, stub, scene_dir):
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    scene_json, arrays = _encoded(scene_dir)
    names = list(arrays)

    @settings(max_examples=60, deadline=None, suppress_health_check=list(HealthCheck))
    @given(
        scene_id=st.from_regex(r"fuzz-[a-z0-9]{1,8}", fullmatch=True),
        mutation=st.sampled_from(["dtype", "shape", "byte_length", "sha", "codec", "encoded", "json", "none"]),
        value=st.integers(min_value=0, max_value=2**40),
        text=st.text(max_size=12),
        chunks=st.lists(
            st.tuples(st.sampled_from([*names, "ghost.npy"]), st.integers(0, 70000), st.binary(max_size=2048)),
            max_size=4,
        ),
    )
    def case(scene_id, mutation, value, text, chunks):
        manifest = _manifest(scene_json, arrays, id=scene_id)
        m = manifest.arrays[value % len(manifest.arrays)]
        if mutation == "dtype":
            m.dtype = text
        elif mutation == "shape":
            m.shape.append(value % 5)
        elif mutation == "byte_length":
            m.byte_length = value
        elif mutation == "sha":
            m.sha256 = text
        elif mutation == "codec":
            m.codec = value % 4
        elif mutation == "encoded":
            m.encoded_length = value
        elif mutation == "json":
            manifest.scene_json = manifest.scene_json[: value % max(len(manifest.scene_json), 1)] + text
        messages = [pb.UploadChunk(chunk=pb.ArrayChunk(name=n, offset=o, data=d)) for n, o, d in chunks]
        try:
            _upload(stub, manifest, messages)
        except grpc.RpcError as error:
            assert error.code() in ALLOWED, (error.code(), error.details())
            assert error.details()

    case()
    assert server.healthy()


def test_reflection_lists_the_services(server):
    from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

    with grpc.insecure_channel(server.target) as channel:
        stub = reflection_pb2_grpc.ServerReflectionStub(channel)
        request = reflection_pb2.ServerReflectionRequest(list_services="")
        reply = next(stub.ServerReflectionInfo(iter([request]), timeout=10))
    names = {s.name for s in reply.list_services_response.service}
    assert {"defocus.v1.DepthService", "grpc.health.v1.Health"} <= names


def test_full_queue_and_cancelling_a_running_job(tmp_path, scene_dir):
    with InProcessServer(tmp_path / "data", "--max-queue", "1") as server, DepthClient(server.target) as client:
        scene_id = client.upload(scene_dir)
        long = refined(5000)
        running = client.submit(scene_id, long)
        for event in client.watch(running):
            if event.status.state == pb.JOB_STATE_RUNNING:
                break
        queued = client.submit(scene_id, long)
        with pytest.raises(DepthServiceError) as info:
            client.submit(scene_id, long)
        assert info.value.code == grpc.StatusCode.RESOURCE_EXHAUSTED and "retry when a job has ended" in str(info.value)
        assert client.cancel(queued).state == pb.JOB_STATE_CANCELLED
        client.cancel(running)
        states = [e.status.state for e in client.watch(running)]
        assert states[-1] == pb.JOB_STATE_CANCELLED
        assert client.status(running).iteration < 5000
        with pytest.raises(DepthServiceError) as info:
            client.result(running, tmp_path / "out")
        assert info.value.code == grpc.StatusCode.FAILED_PRECONDITION and "cancelled" in str(info.value)


def test_tls_and_mutual_tls(tmp_path, scene_dir, capsys):
    from tests.support.certs import make_certificates

    certs = make_certificates(tmp_path)
    ca = certs["ca"].read_bytes()
    tls = ("--tls-cert", str(certs["server"]), "--tls-key", str(certs["server_key"]))
    fast = RetryPolicy(attempts=1)
    with InProcessServer(tmp_path / "tls", *tls) as server:
        with DepthClient(server.target, root_certificates=ca) as client:
            assert client.upload(scene_dir) == "synthetic-1"
        with DepthClient(server.target, retry=fast) as plain, pytest.raises(DepthServiceError):
            plain.held_bytes("synthetic-1")  # plaintext cannot talk to a TLS server
        (tmp_path / "strangers").mkdir()
        strangers = make_certificates(tmp_path / "strangers")
        start = time.monotonic()  # each said at once, not after the retries an unreachable server gets
        for kwargs, problem in (({}, "server-tls"), ({"root_certificates": strangers["ca"].read_bytes()}, "untrusted")):
            with DepthClient(server.target, **kwargs) as client, pytest.raises(TlsMismatch) as mismatch:
                list(client.jobs())
            assert mismatch.value.problem == problem
        assert capture_agent_main(["jobs", "list", "--server", server.target]) == 2
        assert time.monotonic() - start < 10
        err = capsys.readouterr().err
        assert f"the depth server at {server.target} speaks TLS: pass --tls-ca" in err and err.count("\n") == 1
    with InProcessServer(tmp_path / "plain") as server:
        with DepthClient(server.target, root_certificates=ca) as client, pytest.raises(TlsMismatch) as mismatch:
            list(client.jobs())
        assert mismatch.value.problem == "server-plaintext"
    with InProcessServer(tmp_path / "mtls", *tls, "--client-ca", str(certs["ca"])) as server:
        with DepthClient(server.target, root_certificates=ca) as client, pytest.raises(TlsMismatch) as mismatch:
            list(client.jobs())
        assert mismatch.value.problem == "client-certificate"
        pair = (certs["client_key"].read_bytes(), certs["client"].read_bytes())
        with DepthClient(server.target, root_certificates=ca, client_certificate=pair) as client:
            assert client.upload(scene_dir) == "synthetic-1"
        with (
            DepthClient(server.target, root_certificates=ca, retry=fast) as anonymous,
            pytest.raises(DepthServiceError),
        ):
            anonymous.held_bytes("synthetic-1")  # no client certificate: refused in the handshake


def test_non_finite_values_are_refused_while_they_arrive(stub, scene_dir):
    scene_json, arrays = _encoded(scene_dir)
    bad = np.load(scene_dir / "f8.npy")
    bad[5, 7, 1] = np.nan
    arrays = dict(arrays, **{"f8.npy": encode_array("f8.npy", bad)})
    manifest = _manifest(scene_json, arrays, id="nan-1")
    code, details = _code(lambda: _upload(stub, manifest, list(_chunks(arrays))))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "frame f8.npy holds non-finite values" in details
    assert _code(lambda: stub.SubmitJob(pb.SubmitJobRequest(scene_id="nan-1")))[0] == grpc.StatusCode.NOT_FOUND


def test_a_busy_port_or_data_dir_is_refused(tmp_path, server, capsys):
    assert depth_server_main(["serve", "--listen", server.target, "--data-dir", str(tmp_path / "other")]) == 2
    assert "cannot bind (address in use" in capsys.readouterr().err
    assert depth_server_main(["serve", "--listen", "127.0.0.1:0", "--data-dir", str(server.data_dir)]) == 2
    assert "is in use by another depth-server (pid" in capsys.readouterr().err
    assert server.healthy()
