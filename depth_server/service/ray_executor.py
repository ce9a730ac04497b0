"""The ``ray`` executor: each job runs on a Ray actor that owns one device and keeps its models loaded.

The front (the gRPC server) stays the source of truth for scenes, jobs and results, and it is never a Ray
driver itself: a driver process of its own (:mod:`depth_server.service.ray_driver`) joins the cluster, owns
one :class:`~depth_server.service.ray_driver.SolveWorker` actor per slot and runs the slots' jobs, relaying
each iteration's progress (for WatchJob) and the front's cancel (or shutdown), which stops the solve at its
next iteration. The result files come back through Ray's object store and the job queue publishes them
atomically, as with the local executor.

Failures: an actor whose process is killed or whose node is lost raises :class:`WorkerLost`; the job goes
back to the queue and the slot starts a new actor (on whichever node has room). A cluster lost while the
front runs ends the driver process: its running jobs go back to the queue the same way, the front keeps
serving uploads, records and results, and the slots wait until the cluster answers again, then start a new
driver and take the queued jobs.

Actors ask for ``num_gpus=1`` where the cluster has GPUs (the solve runs on ``cuda``), else one CPU each.
Every node needs this project installed (``pip install .``) and, for prior marigold-lcm, the weights at the
path given to ``--marigold``.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import shutil
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from defocus_common.errors import InputError
from defocus_common.solve_options import Progress, SolveRequest
from defocus_common.wire import request_to_json
from depth_server.service import logs, ray_driver
from depth_server.service.executors import WorkerLost, WorkerUnavailable
from depth_server.service.ray_messages import (
    Close,
    CountModelLoads,
    Failed,
    JobProgress,
    JoinFailed,
    Lost,
    ModelLoads,
    Prepare,
    Run,
    SlotReply,
    Stop,
)

log = logging.getLogger("depth_server.ray")
START_HINT = "start one with `ray start --head` (and `ray start --address HEAD:6379` on each GPU host)"
AUTH_HINT = (
    "give this front the cluster's token: RAY_AUTH_MODE=token and RAY_AUTH_TOKEN=… (`ray get-auth-token` on the "
    "head prints it) or the same ~/.ray/auth_token"
)
CONNECT_TIMEOUT_S = 3.0  # a TCP probe of the head's GCS port
JOIN_TIMEOUT_S = 60.0  # the driver's ray.init, a fresh local instance included, on a slow machine
RETRY_S = 2.0  # while the cluster is lost: how often the slots look for it again
WAIT_S = 0.5  # how often a waiting slot looks at `stopping`
WORKER_START_S = 120.0
"""A worker whose actor is not up this long after it was asked for (or a cluster not answering this long) is
reported: in the log and in health (NOT_SERVING with the reason) until it comes up."""
_SOCKET_PATH_MAX = 107  # AF_UNIX
_RAY_SOCKET_SUFFIX = len("/session_2026-12-17_19-55-12_123456_12345/sockets/plasma_store") + 2


FALLBACK_PREFIX = "dsray-"


def _fits(folder: Path) -> bool:
    return len(str(folder)) + _RAY_SOCKET_SUFFIX <= _SOCKET_PATH_MAX


def private_temp_dir(data_dir: Path) -> Path:
    """Where the front's own Ray instance keeps its sockets and session files: ``DATA_DIR/ray/r``. Ray makes the
    folder it is given 0777, so what keeps other local users out (a shared /tmp/ray lets any of them remove a
    raylet's sockets) is its parent, ``DATA_DIR/ray``, mode 0700. Where that path is too long for Ray's Unix
    sockets, ``r`` in a fresh 0700 folder of the server's own (mkdtemp: unique, never followed; in
    ``$RAY_TMPDIR`` where that leaves room, else /tmp), logged, and removed by :meth:`RayExecutor.close`."""
    private = Path(data_dir).absolute() / "ray"
    if _fits(private / "r"):
        private.mkdir(mode=0o700, parents=True, exist_ok=True)
        os.chmod(private, 0o700)
        return private / "r"
    chosen = os.environ.get("RAY_TMPDIR")
    base = chosen if chosen and _fits(Path(chosen) / f"{FALLBACK_PREFIX}xxxxxxxx" / "r") else "/tmp"
    short = Path(tempfile.mkdtemp(prefix=FALLBACK_PREFIX, dir=base)) / "r"
    log.info(
        "ray's sockets go to %s (in a 0700 folder): %s is too long a path for a Unix socket (%d characters at most)",
        short, private, _SOCKET_PATH_MAX,
    )  # fmt: skip
    return short


class ClusterError(InputError):
    """No Ray cluster at the address given, or it cannot be joined."""


def _check_reachable(address: str) -> None:
    split = ray_driver.split_address(address)
    if split is None:
        raise ClusterError(f"--ray-address must be HOST:PORT (the head's GCS port, 6379 by default), got {address!r}")
    reason = ray_driver.tcp_refusal(*split, CONNECT_TIMEOUT_S)
    if reason is not None:
        raise ClusterError(f"--ray-address {address}: no Ray cluster answers there ({reason}); {START_HINT}")


class _Abandon(Exception):
    """The front is stopping while a slot waits for its actor."""


class DriverGone(Exception):
    """The driver process ended (the cluster lost, or the process killed)."""


class Driver:
    """The driver process and the front's ends of its pipes."""

    def __init__(
        self, slots: list[str], address: str | None, num_cpus: int, marigold: str | None, temp_dir: Path | None = None
    ) -> None:
        context = multiprocessing.get_context("spawn")
        control, control_child = context.Pipe()
        ends = {slot: context.Pipe() for slot in slots}
        self.control, self.slots = control, {slot: mine for slot, (mine, _) in ends.items()}
        self.process = context.Process(
            target=ray_driver.main,
            args=(control_child, {s: theirs for s, (_, theirs) in ends.items()}, address, num_cpus, marigold,
                  logs.settings(), None if temp_dir is None else str(temp_dir)),
            name="ray-driver", daemon=True,
        )  # fmt: skip
        self.process.start()
        for end in (control_child, *(theirs for _, theirs in ends.values())):
            end.close()  # only the driver holds these: its end closes them, and the front sees EOF
        self.control_lock = threading.Lock()
        self.gpus, self.gcs = False, ""
        self.lost = False

    def join(self, address: str | None, stopping: Callable[[], bool]) -> None:
        """Wait for the driver to join its cluster; ClusterError if it does not, _Abandon if ``stopping`` comes
        first (the driver ended, either way)."""
        try:
            self.gpus, self.gcs = self._await_ready(address, stopping)
        except (ClusterError, _Abandon):
            self.end()
            raise

    def _await_ready(self, address: str | None, stopping: Callable[[], bool]) -> tuple[bool, str]:
        where = f"--ray-address {address}" if address else "a Ray instance of the front's own"
        deadline = time.monotonic() + JOIN_TIMEOUT_S
        while not self.control.poll(WAIT_S):
            if stopping():
                raise _Abandon()
            if time.monotonic() > deadline:
                hint = f"; if the cluster uses token authentication, {AUTH_HINT}" if address else ""
                raise ClusterError(f"{where}: the driver did not join within {JOIN_TIMEOUT_S:.0f} s{hint}")
        try:
            reply = self.control.recv()
        except (EOFError, OSError):
            reply = JoinFailed(False, f"the driver process ended (exit code {self.process.exitcode})")
        if isinstance(reply, JoinFailed) and reply.auth:
            raise ClusterError(f"{where}: the cluster refused this front ({reply.why}); {AUTH_HINT}")
        if isinstance(reply, JoinFailed):
            raise ClusterError(f"{where}: cannot join the cluster ({reply.why}); {START_HINT}")
        return reply.gpus, reply.gcs

    def call(
        self, slot: str, message: Prepare | Run, progress: Callable[[dict[str, Any]], None], idle: Callable[[], None]
    ) -> SlotReply:
        """Send ``message`` on the slot's pipe; hand each :class:`JobProgress`'s fields to ``progress`` and return
        the first other reply, running ``idle`` between them. DriverGone when the driver ends first."""
        conn = self.slots[slot]
        try:
            conn.send(message)
            while True:
                if conn.poll(ray_driver.POLL_S):
                    reply = conn.recv()
                    if not isinstance(reply, JobProgress):
                        return reply
                    progress(reply.fields)
                idle()
        except (EOFError, OSError):
            self.lost = True
            raise DriverGone() from None

    def model_loads(self) -> int:
        with self.control_lock:
            try:
                self.control.send(CountModelLoads())
                reply: ModelLoads = self.control.recv()
                return reply.count
            except (EOFError, OSError):
                self.lost = True
                raise DriverGone() from None

    def alive(self) -> bool:
        return not self.lost and self.process.is_alive()

    def answering(self, timeout_s: float = ray_driver.GCS_PROBE_S) -> bool:
        """Its cluster's GCS accepts a connection (a lost cluster ends the driver a few seconds later)."""
        return ray_driver.gcs_answers(self.gcs, timeout_s)

    def end(self, timeout_s: float = ray_driver.SHUTDOWN_S + 5) -> None:
        """Ask the driver to end its actors (and its own instance), then make sure it has ended."""
        with self.control_lock:
            try:
                self.control.send(Close())
            except OSError:
                pass
        self.process.join(timeout_s)
        if self.process.is_alive():
            self.process.kill()
            self.process.join()


class RayExecutor:
    """``workers`` slots, each served by a :class:`~depth_server.service.ray_driver.SolveWorker` actor created
    when its thread is about to take a job. Without ``address`` the driver starts a Ray instance of the front's
    own (``num_cpus``, default one per worker; its files in ``temp_dir``, see :func:`private_temp_dir`), stopped by
    :meth:`close`."""

    def __init__(
        self, workers: int, address: str | None, marigold: str | None, *, num_cpus: int | None = None,
        temp_dir: Path | None = None,
    ) -> None:  # fmt: skip
        self.marigold, self.address, self.temp_dir = marigold, address, temp_dir
        self._stuck: dict[str, str] = {}  # slot → why it is reported stuck (WORKER_START_S)
        self.num_cpus = num_cpus or max(workers, 1)
        self.slots = [f"ray-{i}" for i in range(workers)]
        self._ready: dict[str, tuple[Driver, str]] = {}  # slot → the driver its actor belongs to, where it runs
        self._lock = threading.Lock()  # the slot table and the current driver
        self._start_lock = threading.Lock()  # one slot at a time (re)starts the driver
        self._closed, self._told = False, False
        self._lost_at: float | None = None
        if address is not None:
            _check_reachable(address)
        self._driver: Driver | None = self._start_driver()
        self.gpus = self._driver.gpus
        fields = {"workers": workers, "gpus": self.gpus, "address": address or "own instance", "gcs": self._driver.gcs}
        log.info("ray executor", extra={"fields": fields})

    def _start_driver(self, stopping: Callable[[], bool] = lambda: False) -> Driver:
        driver = Driver(self.slots, self.address, self.num_cpus, self.marigold, self.temp_dir)
        driver.join(self.address, stopping)
        return driver

    def _current_driver(self, stopping: Callable[[], bool]) -> Driver | None:
        """The live driver; after a loss, a new one once the cluster answers again (None if stopping first)."""
        while not stopping() and not self._closed:
            pause = RETRY_S
            with self._start_lock:
                driver = self._driver
                if driver is not None and driver.alive():
                    if driver.answering():
                        return driver
                    pause = WAIT_S  # its cluster is going: the driver ends within seconds, or the GCS answers again
                else:
                    if driver is not None:
                        self._forget(driver)
                    try:
                        started = self._restart(stopping)
                    except _Abandon:
                        return None
                    if started is not None:
                        return started
            deadline = time.monotonic() + pause
            while time.monotonic() < deadline and not stopping() and not self._closed:
                time.sleep(WAIT_S)
        return None

    def _restart(self, stopping: Callable[[], bool]) -> Driver | None:
        """A new driver, once the cluster answers (None while it does not, or if close() came meanwhile)."""
        try:
            if self.address is not None:
                _check_reachable(self.address)
            driver = self._start_driver(lambda: stopping() or self._closed)
        except ClusterError as error:
            if not self._told:
                log.error("ray cluster not answering; queued jobs wait for it: %s", error)
                self._told = True
            return None
        with self._lock:
            closed = self._closed
            if not closed:
                self._driver = driver
        if closed:
            driver.end()
            return None
        waited = round(time.monotonic() - (self._lost_at or time.monotonic()), 1)
        what = "ray cluster back" if self._told else "ray driver started again"
        log.warning(f"{what}; queued jobs run again", extra={"fields": {"waited_s": waited}})
        self._lost_at, self._told = None, False
        return driver

    def _forget(self, driver: Driver) -> None:
        """The driver ended (the cluster lost, or its process killed): its slots' actors went with it."""
        with self._lock:
            if self._driver is driver:
                self._driver = None
            for slot in [s for s, (d, _) in self._ready.items() if d is driver]:
                del self._ready[slot]
        driver.end(timeout_s=1.0)  # reaped: its pipes close a moment before its exit code is known
        code = driver.process.exitcode
        what = f"ray driver process ended (exit code {code})"
        # Ray itself may end a driver whose node's raylet died before the driver's own GCS watch does.
        if code == ray_driver.EXIT_CLUSTER_LOST or (driver.gcs and not driver.answering(CONNECT_TIMEOUT_S)):
            what = f"ray cluster lost (its GCS at {driver.gcs} stopped answering; driver exit code {code})"
        log.error(f"{what}; running jobs go back to the queue, the front keeps serving")
        self._lost_at = time.monotonic()

    def fault(self) -> str | None:
        """Why the executor cannot run jobs now, where a worker start or the cluster has taken longer than
        WORKER_START_S; None while it can."""
        with self._lock:
            stuck = next(iter(self._stuck.values()), None)
        lost = self._lost_at is not None and time.monotonic() - self._lost_at > WORKER_START_S
        if stuck is None and lost:
            return f"the Ray cluster has not answered for {time.monotonic() - self._lost_at:.0f} s"
        return stuck

    def _waiting(self, slot: str, since: float) -> None:
        """Report the slot stuck (once, logged) once its actor has been awaited longer than WORKER_START_S."""
        waited = time.monotonic() - since
        if waited <= WORKER_START_S or slot in self._stuck:
            return
        why = (f"worker {slot} has not started within {WORKER_START_S:.0f} s: the Ray cluster cannot place or start "
               "its actor (its resources taken, or its raylet's sockets gone); queued jobs wait for it")  # fmt: skip
        with self._lock:
            self._stuck[slot] = why
        log.error(why)

    def prepare(self, slot: str, stopping: Callable[[], bool]) -> None:
        """Create the slot's actor if it has none (again after a loss), waiting for the cluster and its room; a
        wait past WORKER_START_S is reported (:meth:`fault`) until the actor is up."""
        since = time.monotonic()
        while True:
            driver = self._current_driver(stopping)
            if driver is None:
                return
            if self._slot(slot)[0] is driver:
                return

            def idle() -> None:
                if stopping():
                    raise _Abandon()
                self._waiting(slot, since)

            try:
                reply = driver.call(slot, Prepare(), lambda fields: None, idle)
            except DriverGone:
                continue
            except _Abandon:
                return  # close() ends the driver, and with it the actor being made
            if isinstance(reply, Lost):
                raise WorkerLost(reply.why)
            where = reply.where
            node = f"node {where['node'][:8]} {where['ip']}"
            with self._lock:
                self._ready[slot] = (driver, f"{slot} pid {where['pid']} on {node} ({where['device']})")
                was_stuck = self._stuck.pop(slot, None) is not None
            fields = {"worker": self.where(slot), "waited_s": round(time.monotonic() - since, 1)}
            (log.warning if was_stuck else log.info)("worker ready", extra={"fields": fields})
            return

    def _slot(self, slot: str) -> tuple[Driver | None, str]:
        """The driver the slot's actor belongs to (None before it is ready) and where the actor runs."""
        with self._lock:
            return self._ready.get(slot, (None, f"{slot} (starting)"))

    def where(self, slot: str) -> str:
        return self._slot(slot)[1]

    def model_loads(self) -> int:
        """Model loads of every live actor, summed."""
        driver = self._driver
        return 0 if driver is None else driver.model_loads()

    def run(
        self,
        slot: str,
        scene_dir: Path,
        out_dir: Path,
        request: SolveRequest,
        progress: Callable[[Progress], None],
        should_stop: Callable[[], bool],
    ) -> bool:
        driver, worker = self._slot(slot)
        if driver is None or not driver.alive() or not driver.answering():
            raise WorkerUnavailable(f"worker {worker}: its Ray cluster is not answering")
        stop_sent = False

        def idle() -> None:
            nonlocal stop_sent
            if not stop_sent and should_stop():
                driver.slots[slot].send(Stop())
                stop_sent = True

        message = Run(str(scene_dir), str(out_dir), request_to_json(request))
        try:
            reply = driver.call(slot, message, lambda fields: progress(Progress(**fields)), idle)
        except DriverGone:
            raise WorkerLost(f"worker {worker}: the Ray cluster (or its driver) was lost mid-job") from None
        if isinstance(reply, Lost):
            with self._lock:
                self._ready.pop(slot, None)
            raise WorkerLost(f"worker {worker} {reply.why}")
        if isinstance(reply, Failed):
            raise reply.error
        return reply.finished

    def close(self) -> None:
        self._closed = True
        with self._lock:
            driver, self._driver = self._driver, None
            self._ready.clear()
        if driver is not None:
            driver.end()
        if self.temp_dir is not None and self.temp_dir.parent.name.startswith(FALLBACK_PREFIX):
            shutil.rmtree(self.temp_dir.parent, ignore_errors=True)  # private_temp_dir's own: nothing else uses it
