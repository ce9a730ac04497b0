"""Where jobs run: on this process's devices (``local``) or on a Ray cluster's actors (``ray``).

An executor has worker ``slots``, each served by one thread of the job queue, one job at a time:

    prepare(slot, stopping)   make the slot's worker ready (a Ray actor is created here); blocks
    run(slot, scene_dir, out_dir, request, progress, should_stop) → True finished, False stopped
    where(slot)               which worker (and node) the slot runs on, for the job records
    close()                   end the workers (a Ray instance the front started stops here)

The job queue stays the source of truth for jobs and results either way; a worker lost mid-job raises
:class:`WorkerLost` and the job goes back to the queue (an attempt spent); a worker found unable to start
the job raises :class:`WorkerUnavailable` and the job goes back with its attempts as they were.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Protocol

from defocus_common.solve_options import Progress, SolveRequest

Runner = Callable[[Path, Path, SolveRequest, str, Callable[[Progress], None], Callable[[], bool]], bool]
"""runner(scene_dir, out_dir, request, device, progress, should_stop) → True when it finished, False when
``should_stop`` stopped it (nothing written)."""


class WorkerLost(Exception):
    """The worker running a job went away (its process killed, its node lost): not the job's fault."""


class WorkerUnavailable(WorkerLost):
    """The worker cannot start the job it was handed (its cluster is not answering): the job never ran."""


class Executor(Protocol):
    slots: list[str]

    def prepare(self, slot: str, stopping: Callable[[], bool]) -> None: ...

    def run(
        self,
        slot: str,
        scene_dir: Path,
        out_dir: Path,
        request: SolveRequest,
        progress: Callable[[Progress], None],
        should_stop: Callable[[], bool],
    ) -> bool: ...

    def where(self, slot: str) -> str: ...

    def fault(self) -> str | None:
        """Why no job can run now (health says NOT_SERVING with it); None while jobs can run."""
        ...

    def close(self) -> None: ...


def run_solve(
    scene_dir: Path, out_dir: Path, request: SolveRequest, device: str, progress: Callable[[Progress], None],
    should_stop: Callable[[], bool],
) -> bool:  # fmt: skip
    """Solve a scene directory into ``out_dir`` on ``device``, with this process's model cache."""
    from depth_server.prior.models import PROCESS_MODELS
    from depth_server.solve_job import solve_scene_dir

    solved = solve_scene_dir(
        scene_dir, out_dir, request, device=device, progress=progress, should_stop=should_stop, models=PROCESS_MODELS
    )
    return not solved.result.stopped


class LocalExecutor:
    """One slot per device of this process (``cpu``, ``cuda:0``, …); the slot's name is the device."""

    def __init__(self, devices: list[str], runner: Runner = run_solve) -> None:
        self.slots, self.runner = list(devices), runner

    def prepare(self, slot: str, stopping: Callable[[], bool]) -> None:
        pass

    def run(
        self,
        slot: str,
        scene_dir: Path,
        out_dir: Path,
        request: SolveRequest,
        progress: Callable[[Progress], None],
        should_stop: Callable[[], bool],
    ) -> bool:
        return self.runner(scene_dir, out_dir, request, slot, progress, should_stop)

    def where(self, slot: str) -> str:
        return slot

    def fault(self) -> str | None:
        return None  # its slots are this process's own devices

    def close(self) -> None:
        pass
