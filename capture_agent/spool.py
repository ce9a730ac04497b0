"""The spool: where captured scenes wait, on the rig's disk, until the server holds a verified copy.

Layout under the spool root::

    .partial/<id>/   a capture in progress; its raw/ files are written (fsync) as each frame arrives
    pending/<id>/    complete scenes (moved here by one rename), not yet acknowledged
    done/<id>/       scenes the server acknowledged, with upload.json (the receipt)

Nothing is deleted: a killed capture leaves its .partial folder (reported by ``status``), and a
scene moves to done/ only after the server has verified every array's checksum.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import threading
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from defocus_common.files import fsync_dir, make_folder_private, publish_dir, write_atomic
from defocus_common.ids import SceneId
from defocus_common.scene import SceneError

SPACE_MARGIN_BYTES = 64 * 2**20
"""Free space always left on the spool's disk, beyond a scene's estimate."""


RECEIPT = "upload.json"
"""An uploaded scene's receipt in done/: the server's scene id and when it acknowledged the upload."""


class SpoolFullError(OSError):
    """The spool's disk lacks room for the next scene; nothing was captured."""


@dataclass(frozen=True)
class SpoolState:
    partial: list[Path]
    pending: list[Path]
    done: list[Path]
    free_bytes: int

    def to_json(self) -> dict[str, Any]:
        return {
            "partial": [p.name for p in self.partial],
            "pending": [p.name for p in self.pending],
            "done": [p.name for p in self.done],
            "free_bytes": self.free_bytes,
        }


class Spool:
    """The spool at ``root``; ``create`` makes its folders (a capture), otherwise a missing spool is an error
    (``status`` and ``upload`` never create one from a typo)."""

    def __init__(self, root: str | os.PathLike[str], *, create: bool = True) -> None:
        self.root = Path(root)
        if not create:
            if not (self.root / "pending").is_dir():
                raise FileNotFoundError(f"{self.root}: no spool there (no pending/ folder); check the path")
            return
        for sub in (".partial", "pending", "done"):
            (self.root / sub).mkdir(parents=True, exist_ok=True)
        make_folder_private(self.root)

    def _list(self, sub: str) -> list[Path]:
        folder = self.root / sub
        return sorted(p for p in folder.iterdir() if p.is_dir()) if folder.is_dir() else []

    def state(self) -> SpoolState:
        return SpoolState(
            self._list(".partial"), self._list("pending"), self._list("done"), shutil.disk_usage(self.root).free
        )

    def check_space(self, needed_bytes: int) -> None:
        """Raise :class:`SpoolFullError` unless the disk holds ``needed_bytes`` plus the margin."""
        free = shutil.disk_usage(self.root).free
        if free < needed_bytes + SPACE_MARGIN_BYTES:
            raise SpoolFullError(
                f"spool disk {self.root} has {free / 2**20:.0f} MiB free; the next scene needs about "
                f"{(needed_bytes + SPACE_MARGIN_BYTES) / 2**20:.0f} MiB. Upload and move away done/ scenes or "
                "point rig.toml's [spool] dir at a bigger disk; nothing was captured"
            )

    def new_id(self, name: str, now: datetime | None = None) -> SceneId:
        """A fresh scene id from ``name`` and the time, unused anywhere in the spool."""
        stem = re.sub(r"[^A-Za-z0-9._-]+", "-", name).strip("-.")[:40] or "scene"
        stamp = (now or datetime.now()).strftime("%Y%m%dT%H%M%S")
        taken = {p.name for sub in (".partial", "pending", "done") for p in self._list(sub)}
        candidate, n = f"{stem}-{stamp}", 1
        while candidate in taken:
            n += 1
            candidate = f"{stem}-{stamp}-{n}"
        return SceneId(candidate)

    def begin(self, scene_id: str) -> Path:
        """Create ``.partial/<scene_id>/raw/`` for a capture in progress."""
        folder = self.root / ".partial" / scene_id
        (folder / "raw").mkdir(parents=True, exist_ok=False)
        fsync_dir(folder.parent)
        return folder

    def _move(self, folder: Path, sub: str) -> Path:
        """Move a scene folder into ``sub``/ by one rename, durably; never over an existing one."""
        target = self.root / sub / folder.name
        target.parent.mkdir(exist_ok=True)  # a spool opened without create= may lack done/
        publish_dir(folder, target)
        return target

    def commit(self, partial: Path) -> Path:
        """Move a complete capture into pending/."""
        return self._move(partial, "pending")

    def mark_uploaded(self, scene_dir: Path, receipt: dict[str, Any]) -> Path:
        """Write ``upload.json`` into a pending scene and move it to done/."""
        write_atomic(scene_dir / RECEIPT, (json.dumps(receipt, indent=2) + "\n").encode())
        return self._move(scene_dir, "done")

    def pending_by_capture(self) -> list[Path]:
        """The pending scenes, oldest capture first (scene.json's ``captured_at``; a folder without a readable one
        comes last, by name)."""

        def captured(folder: Path) -> tuple[float, str]:
            try:
                doc = json.loads((folder / "scene.json").read_text(encoding="utf-8"))
            except (OSError, ValueError):
                doc = None
            return _time_of(doc, "captured_at", math.inf), folder.name

        return sorted(self.state().pending, key=captured)

    def uploaded(self) -> list[tuple[Path, str]]:
        """The uploaded scenes (done/), oldest upload first by their receipts' times, with the id the server gave
        each; a folder whose receipt cannot be read is left out."""
        found = []
        for folder in self.state().done:
            try:
                receipt = json.loads((folder / RECEIPT).read_text(encoding="utf-8"))
            except (OSError, ValueError):
                continue
            if isinstance(receipt, dict) and isinstance(receipt.get("server_scene_id"), str):
                found.append((_time_of(receipt, "uploaded_at", 0.0), folder, receipt["server_scene_id"]))
        return [(folder, scene_id) for _, folder, scene_id in sorted(found, key=lambda f: f[0])]


def _time_of(doc: Any, key: str, missing: float) -> float:
    """The ISO 8601 time ``doc[key]`` says (a scene.json's capture, a receipt's upload) in Unix s; ``missing`` where
    ``doc`` is no object or says none."""
    try:
        return datetime.fromisoformat(doc[key]).timestamp()
    except (TypeError, ValueError, KeyError):
        return missing


def upload_pending(
    spool: Spool,
    upload: Callable[[Path], str],
    on_done: Callable[[Path, str], None] | None = None,
    on_skip: Callable[[Path, str], None] | None = None,
) -> list[tuple[Path, str]]:
    """Upload every pending scene with ``upload`` (scene dir → server scene id, raising on failure), in the order
    they were captured.

    A scene moves to done/ only once ``upload`` returned, i.e. the server acknowledged its checksums. A folder
    that is not a readable scene (no scene.json, a damaged one: :class:`SceneError`) stays pending and is passed
    to ``on_skip`` with the reason; the others go on. Any other failure (the server away or refusing) stops the
    loop and propagates; scenes not yet sent stay pending.
    """
    sent = []
    for scene_dir in spool.pending_by_capture():
        try:
            sent.append(upload_pending_one(spool, scene_dir, upload, on_done))
        except SceneError as error:
            if on_skip is not None:
                on_skip(scene_dir, str(error))
    return sent


def watch_spool(
    spool: Spool,
    upload: Callable[[Path], str],
    stop: threading.Event,
    *,
    interval_s: float = 10.0,
    on_done: Callable[[Path, str], None] | None = None,
    on_error: Callable[[Path | None, BaseException], None] | None = None,
) -> int:
    """Upload pending scenes until ``stop`` is set, looking again every ``interval_s``: the uploader that
    runs beside capture. A failed scene (server away, or refused) stays pending and is tried again next
    round; the others go on. Returns how many scenes were uploaded."""
    uploaded = 0
    while not stop.is_set():
        for scene_dir in spool.pending_by_capture():
            if stop.is_set():
                break
            try:
                upload_pending_one(spool, scene_dir, upload, on_done)
                uploaded += 1
            except Exception as error:  # reported, and the scene waits for the next round
                if on_error is not None:
                    on_error(scene_dir, error)
        stop.wait(interval_s)
    return uploaded


def upload_pending_one(
    spool: Spool, scene_dir: Path, upload: Callable[[Path], str], on_done: Callable[[Path, str], None] | None = None
) -> tuple[Path, str]:
    """Upload one pending scene and move it to done/ once the server acknowledged it: (done folder, server id)."""
    scene_id = upload(scene_dir)
    receipt = {"server_scene_id": scene_id, "uploaded_at": datetime.now(timezone.utc).isoformat()}
    done = spool.mark_uploaded(scene_dir, receipt)
    if on_done is not None:
        on_done(done, scene_id)
    return done, scene_id
