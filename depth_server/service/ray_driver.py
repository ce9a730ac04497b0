"""The Ray driver: a process of its own, started by the front's :class:`~depth_server.service.ray_executor.RayExecutor`.

Ray ends a driver process whose cluster (its GCS) stays unreachable for a minute ("The program will
terminate"), so the gRPC front is never a Ray driver itself: this child process is. It joins the cluster (or
starts a Ray instance of its own), owns one :class:`SolveWorker` actor per slot and runs each slot's jobs on
it, talking to the front over one pipe per slot plus a control pipe. It ends when the front says so, when the
front is gone (its pipe closes, even after a SIGKILL) and when the cluster is lost (the GCS stops answering):
the front sees the pipes close, puts running jobs back in its queue and starts a new driver once the cluster
answers again. What the pipes carry: :mod:`depth_server.service.ray_messages`.
"""

from __future__ import annotations

import os
import pickle
import re
import signal
import socket
import tempfile
import threading
import time
from dataclasses import asdict
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from defocus_common.scene import read_scene
from defocus_common.wire import request_from_json
from depth_server.service import logs
from depth_server.service.ray_messages import (
    Close,
    CountModelLoads,
    Done,
    Failed,
    JobProgress,
    Joined,
    JoinFailed,
    Lost,
    ModelLoads,
    Prepare,
    Ready,
    Run,
    SlotReply,
    Stop,
)

POLL_S = 0.25  # how often a running job's actor is asked for its progress (and told of a stop)
GCS_PROBE_S = 1.0  # how often the driver checks that the cluster's GCS still answers
GCS_LOST_AFTER_S = 3.0  # the GCS silent this long: the cluster is lost and this driver ends
SHUTDOWN_S = 15.0  # ray.shutdown given this long before the driver exits regardless
EXIT_CLUSTER_LOST = 3


def tcp_refusal(host: str, port: int, timeout_s: float) -> str | None:
    """Why nothing accepts a TCP connection at ``host:port`` (None when something does)."""
    try:
        socket.create_connection((host, port), timeout=timeout_s).close()
    except OSError as error:
        return error.strerror or type(error).__name__
    return None


def split_address(address: str) -> tuple[str, int] | None:
    """``HOST:PORT`` → (host, port); None when it is not of that form."""
    host, _, port = address.rpartition(":")
    return (host, int(port)) if host and port.isdigit() else None


def gcs_answers(address: str, timeout_s: float = GCS_PROBE_S) -> bool:
    """Whether the GCS at ``address`` (``HOST:PORT``) accepts a TCP connection within ``timeout_s``."""
    split = split_address(address)
    return split is not None and tcp_refusal(*split, timeout_s) is None


class SolveWorker:
    """A Ray actor (``max_concurrency=2``: :meth:`poll` answers while :meth:`solve` runs) solving one job at a
    time on ``device`` with the models of its own process, loaded once."""

    def __init__(self, device: str, marigold: str | None) -> None:
        self.device, self.marigold = device, marigold
        self._lock = threading.Lock()
        self._events: list[dict[str, Any]] = []
        self._stop = False

    def where(self) -> dict[str, Any]:
        import ray

        context = ray.get_runtime_context()
        return {"node": context.get_node_id(), "ip": ray.util.get_node_ip_address(), "pid": os.getpid(),
                "device": self.device}  # fmt: skip

    def model_loads(self) -> int:
        from depth_server.prior.models import PROCESS_MODELS

        return PROCESS_MODELS.loads

    def solve(self, scene: Any, request_doc: dict[str, Any]) -> dict[str, bytes] | None:
        """Solve ``scene`` (a :class:`~defocus_common.scene.Scene`); the result files by relative path, or None
        when a poll asked it to stop."""
        from depth_server.prior.models import PROCESS_MODELS
        from depth_server.solve_job import solve_into

        with self._lock:
            self._events, self._stop = [], False
        request = request_from_json(request_doc, self.marigold)
        with tempfile.TemporaryDirectory(prefix="defocus-result-") as tmp:
            out = Path(tmp) / "result"
            solved = solve_into(
                scene, out, request, device=self.device, progress=self._progress, should_stop=self._should_stop,
                models=PROCESS_MODELS,
            )  # fmt: skip
            if solved.result.stopped:
                return None
            return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}

    def poll(self, stop: bool) -> list[dict[str, Any]]:
        """The progress of the iterations since the last poll; ``stop`` asks the running solve to stop."""
        with self._lock:
            self._stop = self._stop or stop
            events, self._events = self._events, []
        return events

    def _progress(self, progress: Any) -> None:
        with self._lock:
            self._events.append(asdict(progress))

    def _should_stop(self) -> bool:
        with self._lock:
            return self._stop


def _lost_errors() -> tuple[type[BaseException], ...]:
    import ray.exceptions as rex

    return tuple(
        getattr(rex, name)
        for name in ("RayActorError", "ActorUnavailableError", "NodeDiedError", "ObjectLostError", "OwnerDiedError")
        if hasattr(rex, name)
    )


def _sendable(error: BaseException) -> BaseException:
    """``error`` if it crosses a pipe intact, else a RuntimeError with its text."""
    try:
        pickle.loads(pickle.dumps(error))
        return error
    except Exception:
        return RuntimeError(f"{type(error).__name__}: {error}")


class Slot:
    """One slot's actor and the loop serving the slot's pipe."""

    def __init__(self, name: str, conn: Connection, gpus: bool, marigold: str | None) -> None:
        import ray

        self.name, self.conn, self.gpus, self.marigold = name, conn, gpus, marigold
        self.actor: Any = None
        self.where: dict[str, Any] = {}  # the actor's node, IP, pid and device
        self._remote = ray.remote(SolveWorker)

    def serve(self) -> None:
        try:
            while True:
                message = self.conn.recv()
                if isinstance(message, Prepare):
                    self.conn.send(self._prepare())
                elif isinstance(message, Run):
                    self.conn.send(self._run(message))
        except (EOFError, OSError):  # the front is gone or this driver is ending
            return

    def _prepare(self) -> Ready | Lost:
        import ray

        if self.actor is not None:
            return Ready(self.where)
        options: dict[str, Any] = {"max_concurrency": 2, "num_cpus": 1, "max_restarts": 0}
        if self.gpus:
            options["num_gpus"] = 1
        actor = self._remote.options(**options).remote("cuda" if self.gpus else "cpu", self.marigold)
        try:
            self.where = ray.get(actor.where.remote())
        except _lost_errors() as error:
            return Lost(f"worker {self.name} could not start ({type(error).__name__})")
        self.actor = actor
        return Ready(self.where)

    def _run(self, run: Run) -> SlotReply:
        import ray

        actor = self.actor  # this job's, even if the driver's close discards it meanwhile (then a lost actor)
        if actor is None:
            return Lost(f"worker {self.name} has no actor")
        try:
            scene = ray.put(read_scene(Path(run.scene_dir)))
            job = actor.solve.remote(scene, run.request)
            stop = False
            while True:
                done, _ = ray.wait([job], timeout=POLL_S)
                while self.conn.poll():
                    stop = stop or isinstance(self.conn.recv(), Stop)
                for event in ray.get(actor.poll.remote(stop)):
                    self.conn.send(JobProgress(event))
                if done:
                    break
            files = ray.get(job)
        except _lost_errors() as error:
            self.discard()
            return Lost(f"was lost mid-job ({type(error).__name__})")
        except ray.exceptions.RayTaskError as error:  # the solve itself raised: the job's own failure
            cause = getattr(error, "cause", None)
            return Failed(_sendable(cause if isinstance(cause, Exception) else RuntimeError(str(error))))
        except Exception as error:  # the scene could not be read, …
            return Failed(_sendable(error))
        if files is None:
            return Done(False)
        try:
            for name, data in files.items():
                path = Path(run.out_dir) / name
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_bytes(data)
        except OSError as error:  # a full disk among them: the front's queue decides
            return Failed(_sendable(error))
        return Done(True)

    def discard(self) -> None:
        import ray

        actor, self.actor = self.actor, None
        if actor is not None:
            try:
                ray.kill(actor)
            except Exception:  # already gone with its node
                pass


def _watch_gcs(address: str) -> None:
    """End this process once the cluster's GCS has not answered for GCS_LOST_AFTER_S."""
    silent_since: float | None = None
    while True:
        time.sleep(GCS_PROBE_S)
        if gcs_answers(address):
            silent_since = None
            continue
        silent_since = silent_since or time.monotonic()
        if time.monotonic() - silent_since >= GCS_LOST_AFTER_S:
            os._exit(EXIT_CLUSTER_LOST)  # the front says why, from this exit code


def _join_failure(error: BaseException) -> JoinFailed:
    """Why ray.init failed, ``auth`` when on the cluster's token authentication.
    Ray raises the AuthenticationError itself, or a ConnectionError from a RuntimeError whose text holds the
    AuthenticationError's traceback."""
    from ray.exceptions import AuthenticationError

    cause: BaseException | None = error
    while cause is not None:
        text = f"{type(cause).__name__}: {cause}"
        found = re.search(r"AuthenticationError: ([^.\n]*)", text)
        if isinstance(cause, AuthenticationError) or found:
            return JoinFailed(True, found.group(1) if found else str(cause))
        cause = cause.__cause__ or cause.__context__
    return JoinFailed(False, f"{type(error).__name__}: {error}")


def main(
    control: Connection,
    slots: dict[str, Connection],
    address: str | None,
    num_cpus: int,
    marigold: str | None,
    log_settings: tuple[str, bool],
    temp_dir: str | None = None,
) -> None:
    """The driver process: join ``address`` (or start an instance with ``num_cpus``, its sockets and session files
    in ``temp_dir``), then serve the pipes."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a terminal's Ctrl-C is the front's to handle: it says close
    logs.configure(*log_settings)
    import ray

    try:
        if address is not None:
            ray.init(address=address, log_to_driver=False, configure_logging=False)
        else:  # "local": a new instance, even where `ray start` left one that a bare ray.init() would join
            ray.init(
                address="local", num_cpus=num_cpus, include_dashboard=False, log_to_driver=False,
                configure_logging=False, _temp_dir=temp_dir,
            )  # fmt: skip
    except Exception as error:
        control.send(_join_failure(error))
        return
    gpus = ray.cluster_resources().get("GPU", 0) >= 1
    served = [Slot(name, conn, gpus, marigold) for name, conn in slots.items()]
    for slot in served:
        threading.Thread(target=slot.serve, name=f"driver-{slot.name}", daemon=True).start()
    gcs = ray.get_runtime_context().gcs_address
    threading.Thread(target=_watch_gcs, args=(gcs,), name="gcs-watch", daemon=True).start()
    control.send(Joined(gpus, gcs))
    try:
        while True:
            message = control.recv()
            if isinstance(message, CountModelLoads):
                live = [s.actor for s in served if s.actor is not None]
                control.send(ModelLoads(sum(ray.get([a.model_loads.remote() for a in live]))))
            elif isinstance(message, Close):
                break
    except (EOFError, OSError):  # the front is gone (killed, even): end its actors and its instance too
        pass
    threading.Timer(SHUTDOWN_S, os._exit, args=(0,)).start()
    for slot in served:
        slot.discard()
    ray.shutdown()
    os._exit(0)
