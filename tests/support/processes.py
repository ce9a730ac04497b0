"""Processes a test started, followed by PID from the process it started them from (psutil compares start times,
so a PID the machine reuses is never taken for one of them). Tests that start Ray check and clean up only what
they started: another test's Ray instance still winding down is none of their business."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
import time
from collections.abc import Iterator

import psutil

RAY_AGENTS = ("ray::DashboardAgent", "ray::RuntimeEnvAgent")  # a raylet's helpers: they notice its end late


class ProcessTree:
    """Every process descending from the roots given to :meth:`track`, including those started after it was
    tracked (each look walks the children of every process still alive), and those orphaned since."""

    def __init__(self, children_since: set[int] | None = None) -> None:
        """``children_since``: also track every child of this process whose PID is not in the set."""
        self._known: dict[int, psutil.Process] = {}
        self._children_since = children_since

    def track(self, pid: int) -> ProcessTree:
        with contextlib.suppress(psutil.NoSuchProcess):
            process = psutil.Process(pid)
            self._known.setdefault(process.pid, process)
        self.refresh()
        return self

    def refresh(self) -> None:
        """Take in the children of every tracked process: call it before a parent that reaps its children (a
        ``ray.shutdown``) ends, so that orphans it leaves are still followed."""
        if self._children_since is not None:
            for child in psutil.Process().children():
                if child.pid not in self._children_since and not _shared_helper(child):
                    self._known.setdefault(child.pid, child)
        for process in list(self._known.values()):
            with contextlib.suppress(psutil.Error):
                for child in process.children(recursive=True):
                    self._known.setdefault(child.pid, child)

    def left(self, agents: bool = True) -> list[str]:
        """The tracked processes still running, as "PID COMMAND LINE" (zombies have exited: left out; the raylet's
        agents left out unless ``agents``)."""
        self.refresh()
        out = []
        for process in self._known.values():
            try:
                if not process.is_running() or process.status() == psutil.STATUS_ZOMBIE:
                    continue
                line = f"{process.pid} {' '.join(process.cmdline()) or process.name()}"
            except psutil.Error:
                continue
            if agents or not any(agent in line for agent in RAY_AGENTS):
                out.append(line)
        return out

    def wait_gone(self, timeout_s: float, agents: bool = True) -> list[str]:
        """Wait up to ``timeout_s`` for every tracked process to end; the ones still running then."""
        deadline = time.monotonic() + timeout_s
        while (left := self.left(agents)) and time.monotonic() < deadline:
            time.sleep(0.25)
        return left

    def kill(self) -> None:
        """SIGKILL every tracked process still running and reap the ones that are this process's children."""
        self.refresh()
        for process in self._known.values():
            with contextlib.suppress(psutil.Error):
                if process.is_running():
                    process.kill()
        psutil.wait_procs([p for p in self._known.values() if _alive(p)], timeout=10)


def _shared_helper(process: psutil.Process) -> bool:
    """multiprocessing's resource tracker: started once for this process by the first spawn, kept for the next."""
    try:
        return any("resource_tracker" in part for part in process.cmdline())
    except psutil.Error:
        return True


def _alive(process: psutil.Process) -> bool:
    try:
        return process.is_running()
    except psutil.Error:
        return False


@contextlib.contextmanager
def started_here(grace_s: float = 30.0) -> Iterator[ProcessTree]:
    """Track the processes this process starts inside the block (a Ray instance of ``ray.init``, its drivers, and
    what they start; :meth:`ProcessTree.refresh` before ``ray.shutdown``); at the end wait up to ``grace_s`` for
    them to end and SIGKILL what is left."""
    tree = ProcessTree(children_since={child.pid for child in psutil.Process().children()})
    try:
        yield tree
    finally:
        tree.wait_gone(grace_s, agents=False)
        tree.kill()


@contextlib.contextmanager
def ray_temp_dir() -> Iterator[str]:
    """A Ray temporary folder of its own (``RAY_TMPDIR``) for the block, short enough for Ray's socket paths;
    removed at the end."""
    folder = tempfile.mkdtemp(prefix="ray-", dir="/tmp")
    previous = os.environ.get("RAY_TMPDIR")
    os.environ["RAY_TMPDIR"] = folder
    try:
        yield folder
    finally:
        if previous is None:
            os.environ.pop("RAY_TMPDIR", None)
        else:
            os.environ["RAY_TMPDIR"] = previous
        shutil.rmtree(folder, ignore_errors=True)
