"""A job on the depth server as the rig sees it: its state, status and progress events, read from the wire once
(:class:`~capture_agent.client.DepthClient` returns these, never protobuf messages)."""

from __future__ import annotations

import enum
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from typing import Any

from defocus.v1 import depth_service_pb2 as pb
from defocus_common.cli.progress import Bars
from defocus_common.solve_options import COST_VOLUME_STAGE


class JobState(enum.IntEnum):
    """A job's state; the values are the wire's ``JobState`` numbers."""

    UNSPECIFIED = pb.JOB_STATE_UNSPECIFIED
    QUEUED = pb.JOB_STATE_QUEUED
    RUNNING = pb.JOB_STATE_RUNNING
    FINISHED = pb.JOB_STATE_FINISHED
    FAILED = pb.JOB_STATE_FAILED
    CANCELLED = pb.JOB_STATE_CANCELLED

    @property
    def label(self) -> str:
        """The state in words: ``queued``, ``running``, ``finished``, ``failed``, ``cancelled``."""
        return self.name.lower()

    @property
    def ended(self) -> bool:
        return self in (JobState.FINISHED, JobState.FAILED, JobState.CANCELLED)


@dataclass(frozen=True)
class JobStatus:
    """One job: ``created_at``/``finished_at`` in Unix seconds (0 = not yet); while running, ``stage`` is the
    solve's stage (``cost volume`` or ``iterations``) with ``step`` of ``steps`` done; ``worker`` ran its latest
    attempt; ``error`` says why it failed."""

    job_id: str
    scene_id: str
    state: JobState
    queue_position: int = 0
    attempts: int = 0
    error: str = ""
    iteration: int = 0
    iterations: int = 0
    created_at: float = 0.0
    finished_at: float = 0.0
    cancel_requested: bool = False
    worker: str = ""
    stage: str = ""
    step: int = 0
    steps: int = 0

    @classmethod
    def from_proto(cls, message: pb.JobStatus) -> JobStatus:
        values = {name: getattr(message, name) for name in cls.__dataclass_fields__}
        return cls(**{**values, "state": _state(message.state)})

    def to_json(self) -> dict[str, Any]:
        """The jobs CLI's ``--json`` object (the state in words)."""
        return {**asdict(self), "state": self.state.label}

    def line(self) -> str:
        """One line for a person: id, creation time (local), state (queue place, running stage, error), scene,
        attempts, worker."""
        from datetime import datetime

        when = datetime.fromtimestamp(self.created_at).strftime("%Y-%m-%d %H:%M:%S") if self.created_at else "?"
        extra = f" #{self.queue_position}" if self.queue_position else ""
        extra += f" {self.stage} {self.step}/{self.steps}" if self.state == JobState.RUNNING and self.stage else ""
        extra += f" — {self.error}" if self.error else ""
        ran = f"  on {self.worker}" if self.worker else ""
        return (
            f"{self.job_id}  {when}  {self.state.label:<9}{extra}  scene {self.scene_id}  attempts {self.attempts}{ran}"
        )


@dataclass(frozen=True)
class JobProgress:
    """One step of the running solve's ``stage``: ``iteration`` of ``iterations`` (the cost volume's hypotheses,
    or the optimiser's iterations, whose ``loss`` and affine scale ``alpha``/``beta`` in metres come with it)."""

    iteration: int
    iterations: int
    stage: str
    elapsed_s: float
    loss: float | None = None
    alpha: float | None = None
    beta: float | None = None

    @classmethod
    def from_proto(cls, message: pb.Progress) -> JobProgress:
        def optional(name: str) -> float | None:
            return getattr(message, name) if message.HasField(name) else None

        return cls(message.iteration, message.iterations, message.stage, message.elapsed_s, optional("loss"),
                   optional("alpha"), optional("beta"))  # fmt: skip


@dataclass(frozen=True)
class JobEvent:
    """What WatchJob sends: the job's status, with ``progress`` on a step of the solve (None otherwise)."""

    status: JobStatus
    progress: JobProgress | None = None

    @classmethod
    def from_proto(cls, message: pb.JobEvent) -> JobEvent:
        progress = JobProgress.from_proto(message.progress) if message.HasField("progress") else None
        return cls(JobStatus.from_proto(message.status), progress)


class JobNotFinished(RuntimeError):
    """A job ended other than finished (so it has no result), or its end is unknown; ``status`` is its last."""

    def __init__(self, job_id: str, status: JobStatus | None) -> None:
        state = status.state.label if status is not None else "unknown"
        reason = f": {status.error}" if status is not None and status.error else ""
        super().__init__(f"job {job_id} ended {state}{reason}")
        self.status = status


def follow(events: Iterable[JobEvent], bars: Bars) -> JobStatus | None:
    """Show a job's events (:meth:`~capture_agent.client.DepthClient.watch`) as progress, a bar per stage (the cost
    volume's hypotheses, the iterations), until they end; returns the last status (None: no event came)."""
    final = None
    running = ""  # the stage whose bar shows
    for event in events:
        final, p = event.status, event.progress
        if p is not None:
            stage = COST_VOLUME_STAGE if p.stage == COST_VOLUME_STAGE else "solve"
            if running != stage:
                bars.start(stage)
                running = stage
            bars(stage, p.iteration, max(p.iterations, p.iteration), "" if p.loss is None else f"loss {p.loss:.3e}")
        elif final.state == JobState.QUEUED and final.queue_position:
            bars.describe("solve", f"queued #{final.queue_position}")
        elif final.state == JobState.RUNNING and not running:
            bars.start("solve")
            bars.describe("solve", "running")
            running = "solve"
    return final


def _state(value: int) -> JobState:
    try:
        return JobState(value)
    except ValueError:  # a newer server's state: not one this agent can act on
        return JobState.UNSPECIFIED
