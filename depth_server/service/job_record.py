"""A job's vocabulary: its states (:class:`JobState`), its durable record (:class:`JobRecord`, one JSON file) and
the event its watchers receive (:class:`JobEvent`)."""

from __future__ import annotations

import enum
import time
from dataclasses import dataclass, field, fields
from typing import Any

from defocus_common.solve_options import Progress


class JobState(str, enum.Enum):
    """A job's state; its value is the word its record stores and the pages show (a member equals that string)."""

    QUEUED = "queued"
    RUNNING = "running"
    FINISHED = "finished"
    FAILED = "failed"
    CANCELLED = "cancelled"

    def __str__(self) -> str:
        return self.value

    def __format__(self, spec: str) -> str:
        return format(self.value, spec)

    @property
    def ended(self) -> bool:
        """Finished, failed or cancelled: nothing will change it again."""
        return self in (JobState.FINISHED, JobState.FAILED, JobState.CANCELLED)

    @property
    def waiting_or_running(self) -> bool:
        """Queued or running: it holds a place in its rig's share of the queue."""
        return self in (JobState.QUEUED, JobState.RUNNING)


@dataclass(frozen=True)
class JobRecord:
    job_id: str
    rig: str
    scene_id: str
    options: dict[str, Any]  # the solve request as JSON (defocus_common.wire.request_to_json)
    state: JobState = JobState.QUEUED
    created_at: float = field(default_factory=time.time)
    started_at: float | None = None
    finished_at: float | None = None
    error: str = ""
    iteration: int = 0
    iterations: int = 0  # the optimiser iterations the job runs at most (SolveRequest.iterations)
    stage: str = ""  # while running: the solve's stage (defocus_common.solve_options), its step of steps
    step: int = 0
    steps: int = 0
    attempts: int = 0
    cancel_requested: bool = False
    worker: str = ""  # the worker (and node) of the latest attempt
    result_bytes: int = 0  # disk bytes of the published result (counted in the rig's quota)

    def __post_init__(self) -> None:
        object.__setattr__(self, "state", JobState(self.state))  # ValueError for a word that is not a state

    @classmethod
    def from_json(cls, doc: Any) -> JobRecord:
        known = {f.name for f in fields(cls)}
        if not isinstance(doc, dict) or not {"job_id", "rig", "scene_id", "options"} <= doc.keys():
            raise ValueError("not a job record")
        return cls(**{k: v for k, v in doc.items() if k in known})


@dataclass(frozen=True)
class JobEvent:
    record: JobRecord
    queue_position: int
    progress: Progress | None = None  # on the solve's per-step events
