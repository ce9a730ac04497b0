"""What the gRPC front (:class:`~depth_server.service.ray_executor.RayExecutor`) and its Ray driver process
(:mod:`depth_server.service.ray_driver`) say to each other over their pipes (pickled, so every type here is
importable on both sides and holds only plain values).

Control pipe: the driver first sends :class:`Joined` or :class:`JoinFailed`; then the front asks
:class:`CountModelLoads` (→ :class:`ModelLoads`) and ends it with :class:`Close` (or by closing the pipe).

One pipe per slot, front → driver: :class:`Prepare` → :class:`Ready` or :class:`Lost`; :class:`Run` →
:class:`JobProgress`…, then :class:`Done`, :class:`Lost` or :class:`Failed`; :class:`Stop` while it runs asks
the solve to stop.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Joined:
    """The driver is in its cluster: whether the cluster has a GPU, and its GCS address (HOST:PORT)."""

    gpus: bool
    gcs: str


@dataclass(frozen=True)
class JoinFailed:
    """ray.init failed: ``auth`` when the cluster refused the front's token authentication; ``why`` in words."""

    auth: bool
    why: str


@dataclass(frozen=True)
class CountModelLoads:
    """How many times the live actors have loaded a model, summed."""


@dataclass(frozen=True)
class ModelLoads:
    count: int


@dataclass(frozen=True)
class Close:
    """End the actors and the driver (its own Ray instance too)."""


@dataclass(frozen=True)
class Prepare:
    """Start the slot's actor unless it runs."""


@dataclass(frozen=True)
class Ready:
    """The slot's actor runs: ``where`` its node id, ip, pid and device."""

    where: dict[str, Any]


@dataclass(frozen=True)
class Lost:
    """The slot's actor could not start or was lost (its node, its process): the job goes back in the queue."""

    why: str


@dataclass(frozen=True)
class Run:
    """Solve the scene in ``scene_dir`` into ``out_dir`` (both on storage the driver shares), ``request`` the solve
    request's JSON mapping (:func:`defocus_common.wire.request_to_json`)."""

    scene_dir: str
    out_dir: str
    request: dict[str, Any]


@dataclass(frozen=True)
class Stop:
    """Ask the running solve to stop (a cancel, a shutdown)."""


@dataclass(frozen=True)
class JobProgress:
    """One progress event of the running solve: :class:`defocus_common.solve_options.Progress`'s fields."""

    fields: dict[str, Any]


@dataclass(frozen=True)
class Done:
    """The solve ended: ``finished`` with its files written to the run's ``out_dir``, or stopped."""

    finished: bool


@dataclass(frozen=True)
class Failed:
    """The solve (or reading its scene, or writing its files) raised ``error``: the job's own failure."""

    error: BaseException


SlotReply = Ready | Lost | Done | Failed
