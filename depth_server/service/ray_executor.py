"""The ``ray`` executor: each job runs on a Ray actor that owns one device and keeps its models loaded.

The front (the gRPC server) stays the source of truth for scenes, jobs and results. For a job it puts the
scene (metadata and arrays) into Ray's object store, calls its slot's :class:`SolveWorker` actor, and polls
it while it runs: the poll brings the iterations done since the last one (for WatchJob) and carries a cancel
(or the front's shutdown) to the actor, whose solve stops at its next iteration. The result files come back
through the object store and the job queue publishes them atomically, as with the local executor.

An actor whose process is killed or whose node is lost raises :class:`WorkerLost`: the job goes back to the
queue and the slot starts a new actor (on whichever node has room) before it takes another job.

Actors ask for ``num_gpus=1`` where the cluster has GPUs (the solve runs on ``cuda``), else one CPU each.
Every node needs this project installed (``pip install .``) and, for prior marigold-lcm, the weights at the
path given to ``--marigold``.
"""

from __future__ import annotations

import logging
import os
import socket
import tempfile
import threading
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

from defocus_common.errors import InputError
from defocus_common.scene import read_scene
from defocus_common.solve_options import SolveRequest
from defocus_common.wire import request_from_json, request_to_json
from depth_server.service.executors import WorkerLost

log = logging.getLogger("depth_server.ray")
START_HINT = "start one with `ray start --head` (and `ray start --address HEAD:6379` on each GPU host)"
POLL_S = 0.25  # how often the front asks a running actor for its progress (and tells it of a cancel)
CONNECT_TIMEOUT_S = 3.0


class ClusterError(InputError):
    """No Ray cluster at the address given, or it cannot be joined."""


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
        from depth_server.results import write_outputs
        from depth_server.scene_solve import solve_scene

        with self._lock:
            self._events, self._stop = [], False
        request = request_from_json(request_doc, self.marigold)
        solved = solve_scene(
            scene, request, device=self.device, progress=self._progress, should_stop=self._should_stop,
            models=PROCESS_MODELS,
        )  # fmt: skip
        if solved.result.stopped:
            return None
        with tempfile.TemporaryDirectory(prefix="defocus-result-") as tmp:
            out = Path(tmp) / "result"
            write_outputs(out, scene, solved)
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


def _check_reachable(address: str) -> None:
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        raise ClusterError(f"--ray-address must be HOST:PORT (the head's GCS port, 6379 by default), got {address!r}")
    try:
        socket.create_connection((host, int(port)), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as error:
        reason = error.strerror or type(error).__name__
        raise ClusterError(f"--ray-address {address}: no Ray cluster answers there ({reason}); {START_HINT}") from None


def _lost_errors() -> tuple[type[BaseException], ...]:
    import ray.exceptions as rex

    return tuple(
        getattr(rex, name)
        for name in ("RayActorError", "ActorUnavailableError", "NodeDiedError", "ObjectLostError", "OwnerDiedError")
        if hasattr(rex, name)
    )


class RayExecutor:
    """``workers`` slots, each served by a :class:`SolveWorker` actor created when its thread is about to take
    a job. Without ``address`` the front starts a Ray instance of its own (stopped by :meth:`close`)."""

    def __init__(self, workers: int, address: str | None, marigold: str | None, *, num_cpus: int | None = None):
        import ray

        self.marigold = marigold
        self.slots = [f"ray-{i}" for i in range(workers)]
        self._actors: dict[str, Any] = {}
        self._where: dict[str, str] = {}
        self._lock = threading.Lock()
        self.owns_instance = address is None
        if address is not None:
            _check_reachable(address)
        if ray.is_initialized():  # this process is a driver already (the tests' shared instance)
            self.owns_instance = False
        elif address is not None:
            try:
                ray.init(address=address, log_to_driver=False, configure_logging=False)
            except (ConnectionError, RuntimeError) as error:
                raise ClusterError(
                    f"--ray-address {address}: cannot join the cluster ({error}); {START_HINT}"
                ) from None
        else:
            ray.init(
                num_cpus=num_cpus or max(workers, 1), include_dashboard=False, log_to_driver=False,
                configure_logging=False,
            )  # fmt: skip
        self.gpus = ray.cluster_resources().get("GPU", 0) >= 1
        self._remote = ray.remote(SolveWorker)
        log.info(
            "ray executor",
            extra={"fields": {"workers": workers, "gpus": self.gpus, "own_instance": self.owns_instance}},
        )

    def prepare(self, slot: str, stopping: Callable[[], bool]) -> None:
        """Create the slot's actor if it has none (again after a loss), waiting for the cluster to have room."""
        import ray

        if slot in self._actors:
            return
        options: dict[str, Any] = {"max_concurrency": 2, "num_cpus": 1, "max_restarts": 0}
        if self.gpus:
            options["num_gpus"] = 1
        actor = self._remote.options(**options).remote("cuda" if self.gpus else "cpu", self.marigold)
        ready = actor.where.remote()
        while not stopping():
            done, _ = ray.wait([ready], timeout=1.0)
            if done:
                try:
                    where = ray.get(ready)
                except _lost_errors() as error:
                    raise WorkerLost(f"worker {slot} could not start ({type(error).__name__})") from None
                with self._lock:
                    self._actors[slot] = actor
                    node = f"node {where['node'][:8]} {where['ip']}"
                    self._where[slot] = f"{slot} pid {where['pid']} on {node} ({where['device']})"
                log.info("worker ready", extra={"fields": {"worker": self._where[slot]}})
                return
        ray.kill(actor)

    def where(self, slot: str) -> str:
        with self._lock:
            return self._where.get(slot, f"{slot} (starting)")

    def model_loads(self) -> int:
        """Model loads of every live actor, summed."""
        import ray

        with self._lock:
            actors = list(self._actors.values())
        return sum(ray.get([a.model_loads.remote() for a in actors]))

    def run(
        self,
        slot: str,
        scene_dir: Path,
        out_dir: Path,
        request: SolveRequest,
        progress: Callable[[Any], None],
        should_stop: Callable[[], bool],
    ) -> bool:
        import ray

        from depth_server.solve import Progress

        actor = self._actors[slot]
        scene = ray.put(read_scene(scene_dir))
        job = actor.solve.remote(scene, request_to_json(request))
        try:
            while True:
                done, _ = ray.wait([job], timeout=POLL_S)
                for event in ray.get(actor.poll.remote(should_stop())):
                    progress(Progress(**event))
                if done:
                    break
            files = ray.get(job)
        except _lost_errors() as error:
            self._lose(slot)
            raise WorkerLost(f"worker {self.where(slot)} was lost mid-job ({type(error).__name__})") from None
        except ray.exceptions.RayTaskError as error:  # the solve itself raised: the job's own failure
            cause = getattr(error, "cause", None)
            raise (cause if isinstance(cause, Exception) else RuntimeError(str(error))) from None
        if files is None:
            return False
        for name, data in files.items():
            path = out_dir / name
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(data)
        return True

    def _lose(self, slot: str) -> None:
        import ray

        with self._lock:
            actor = self._actors.pop(slot, None)
        if actor is not None:
            try:
                ray.kill(actor)
            except Exception:  # already gone with its node
                pass

    def close(self) -> None:
        import ray

        for slot in list(self._actors):
            self._lose(slot)
        if self.owns_instance and ray.is_initialized():
            ray.shutdown()
