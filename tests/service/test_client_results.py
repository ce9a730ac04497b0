"""The client writes result files to disk as they stream in, publishes them only when all arrived whole, and
leaves nothing behind when a stream is damaged, hostile or cut."""

import hashlib

import grpc
import pytest

from capture_agent.client import DepthClient, DepthServiceError, RetryPolicy
from defocus.v1 import depth_service_pb2 as pb


def _file(name: str, data: bytes, chunk: int = 3) -> list[pb.ResultChunk]:
    head = pb.ResultChunk(file=pb.ResultFile(name=name, byte_length=len(data), sha256=hashlib.sha256(data).hexdigest()))
    pieces = [
        pb.ResultChunk(chunk=pb.ArrayChunk(name=name, data=data[i : i + chunk])) for i in range(0, len(data), chunk)
    ]
    return [head, *pieces]


class _Stub:
    def __init__(self, *streams):
        self.streams = list(streams)

    def GetResult(self, request, timeout=None, metadata=None):
        yield from self.streams.pop(0)()


class _Cut(grpc.RpcError):
    def code(self):
        return grpc.StatusCode.UNAVAILABLE

    def details(self):
        return "connection reset"


def _client(*streams) -> DepthClient:
    client = DepthClient("127.0.0.1:9", retry=RetryPolicy(attempts=3, first_delay_s=0.01, max_delay_s=0.01))
    client.stub = _Stub(*streams)
    return client


def _chunk(name: str, data: bytes) -> pb.ResultChunk:
    return pb.ResultChunk(chunk=pb.ArrayChunk(name=name, data=data))


META = pb.ResultChunk(metadata=pb.ResultMetadata(final_loss=0.5, iterations_run=3))


def test_files_arrive_whole_after_a_cut_stream_is_retried(tmp_path):
    def cut():
        yield META
        yield from _file("depth.npy", b"0123456789")[:2]
        raise _Cut()

    def whole():
        yield META
        yield from _file("depth.npy", b"0123456789")
        yield from _file("solve.json", b"{}")

    with _client(cut, whole) as client:
        metadata = client.result("a" * 32, tmp_path / "out")
    assert metadata.iterations_run == 3
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["depth.npy", "solve.json"]  # no part files
    assert (tmp_path / "out" / "depth.npy").read_bytes() == b"0123456789"


CALIBRATION_DOC = (
    '[{"file": "f8.npy", "f_number": 8.0, "gain": [1.0, 1.0, 1.0], "corner_illumination": 0.8, "shift_px": [0.5, '
    '-0.25], "rotation_deg": 0.01, "scale": 1.0, "registered": true, "reason": null, '
    '"applied": {"pose": true, "gain": false, "vignetting": true}}]'
)


@pytest.mark.parametrize(
    ("stream", "message"),
    [
        (lambda: [META, *_file("depth.npy", b"abc")[:1], _chunk("depth.npy", b"abd")], "depth.npy arrived damaged"),
        (lambda: [META, *_file("../escape", b"x")], "result file name '../escape' refused"),
        (lambda: [META, *_file(".hidden", b"x")], "result file name '.hidden' refused"),
        (lambda: [META, _chunk("depth.npy", b"x")], "outside its file"),
        (lambda: _file("depth.npy", b"x"), "without its metadata"),
        (lambda: [pb.ResultChunk(metadata=pb.ResultMetadata(metrics_json="{")), *_file("depth.npy", b"x")], "JSON"),
        (lambda: [pb.ResultChunk(metadata=pb.ResultMetadata(self_calibration_json="[1")), *_file("depth.npy", b"x")],
         "JSON"),
        *[(lambda doc=doc: [pb.ResultChunk(metadata=pb.ResultMetadata(self_calibration_json=doc)),
                            *_file("depth.npy", b"x")], "a list of frame calibrations")
          for doc in ('{"f_number": 8}', "[7]", '[{"f_number": 8}]', CALIBRATION_DOC.replace("[1.0, 1.0, 1.0]", "[]"),
                      CALIBRATION_DOC.replace("8.0", "NaN"), CALIBRATION_DOC.replace("true", "false"),
                      CALIBRATION_DOC.replace('"gain": false', '"gain": 0'))],
    ],
)  # fmt: skip
def test_damaged_or_hostile_results_leave_nothing(tmp_path, stream, message):
    with _client(lambda: iter(stream())) as client, pytest.raises(DepthServiceError, match=message) as caught:
        client.result("a" * 32, tmp_path / "out")
    assert caught.value.code == grpc.StatusCode.DATA_LOSS
    assert list((tmp_path / "out").iterdir()) == [] and not (tmp_path / "escape").exists()


def test_an_earlier_result_is_never_overwritten(tmp_path):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "report.html").write_text("mine")
    with _client(lambda: iter([META, *_file("report.html", b"theirs")])) as client, pytest.raises(FileExistsError):
        client.result("a" * 32, tmp_path / "out")
    assert (tmp_path / "out" / "report.html").read_text() == "mine"
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["report.html"]


def test_a_result_folders_summary_travels_the_wire_unchanged(tmp_path):
    """solve.json + metrics.json → ResultMetadata → the client's summary: the same values, None where unset."""
    import json

    from defocus_common.results import ResultSummary
    from defocus_common.wire import summary_from_proto, summary_to_proto

    metrics = {"abs_rel": 0.034, "rmse_m": 0.28, "delta1": 0.97, "valid_pixels": 1200, "view": "DSLR"}
    calibration = json.loads(CALIBRATION_DOC)
    solve = {"iterations_run": 7, "final_loss": 1.5e-3, "alpha": 0.8, "beta": 0.1, "notes": ["a PSF clamped"],
             "timings": {"total_s": 2.5}, "warnings": ["the camera moved"],
             "self_calibration": calibration}  # fmt: skip
    (tmp_path / "solve.json").write_text(json.dumps(solve))
    (tmp_path / "metrics.json").write_text(json.dumps(metrics))
    summary = ResultSummary.from_folder(tmp_path)
    assert summary == ResultSummary(7, 1.5e-3, 0.8, 0.1, ("a PSF clamped",), {"total_s": 2.5}, metrics,
                                    ("the camera moved",), tuple(calibration))  # fmt: skip
    assert summary_from_proto(summary_to_proto(summary)) == summary
    lines = summary.lines()
    assert ("self-calibration f/8: gain R/G/B 1.000/1.000/1.000 (+0.0 % from the metadata), corners 0.800 of the "
            "AIF's, shift (+0.50, -0.25) px, roll +0.010°, scale 1.00000; left as it was, within the fit's "
            "precision: gain") in lines  # fmt: skip
    assert "warning: the camera moved" in lines
    (tmp_path / "metrics.json").unlink()
    (tmp_path / "solve.json").write_text(json.dumps({**solve, "alpha": None, "beta": None}))
    unscored = ResultSummary.from_folder(tmp_path)
    assert unscored.metrics is None and unscored.alpha_m is None and unscored.scale_words() == ""
    assert summary_from_proto(summary_to_proto(unscored)) == unscored
    said = ResultSummary(0, 1.557e-4, blurred_f_numbers=(8.0, 4.0), prior="none")  # what a field user reads:
    assert said.steps_words() == "depth from the cost volume of the all-in-focus frame and 2 blurred (f/8, f/4)"
    assert summary_from_proto(summary_to_proto(said)) == said
    refined = ResultSummary(200, 1e-3, blurred_f_numbers=(8.0,), prior="marigold-lcm").steps_words()
    assert refined == (
        "depth from the cost volume of the all-in-focus frame and 1 blurred (f/8), refined by 200 iterations of the "
        "marigold-lcm prior"
    )


def test_job_statuses_and_events_read_from_the_wire():
    from capture_agent.job_status import JobEvent, JobState, JobStatus

    message = pb.JobStatus(job_id="a" * 32, scene_id="s-1", state=pb.JOB_STATE_RUNNING, attempts=2, stage="iterations",
                           step=3, steps=9, worker="w0")  # fmt: skip
    status = JobStatus.from_proto(message)
    assert status.state is JobState.RUNNING and status.state == pb.JOB_STATE_RUNNING and not status.state.ended
    assert status.to_json()["state"] == "running" and (status.step, status.steps, status.attempts) == (3, 9, 2)
    assert "running   iterations 3/9" in status.line() and "on w0" in status.line()
    assert JobStatus.from_proto(pb.JobStatus(state=99)).state is JobState.UNSPECIFIED  # a newer server's state
    bare = JobEvent.from_proto(pb.JobEvent(status=message))
    assert bare.progress is None
    event = JobEvent.from_proto(pb.JobEvent(status=message, progress=pb.Progress(iteration=3, iterations=9, loss=0.5)))
    assert (event.progress.iteration, event.progress.loss, event.progress.alpha) == (3, 0.5, None)
    assert all(JobState(s).ended == (s in (3, 4, 5)) for s in range(6))
