"""The server's scene store: resumable uploads staged on disk, verified, then published atomically.

    DATA/uploads/<rig>/<scene id>/manifest.pb, <array>.part   encoded bytes as they arrive
    DATA/scenes/<rig>/<scene id>/scene.json, *.npy, .manifest.pb   verified scenes, never overwritten

Bytes are appended as they arrive, so what a restarted server holds is exactly what QueryUpload
reports. Every limit is checked from the manifest, before any byte is stored.
"""

from __future__ import annotations

import json
import os
import shutil
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from defocus.v1 import depth_service_pb2 as pb
from defocus_common.scene import SceneError, parse_scene_info, read_scene
from defocus_common.wire import WireError, check_array_manifest, decode_stream
from depth_server.service.errors import (
    Aborted,
    AlreadyExists,
    FailedPrecondition,
    InvalidArgument,
    NotFound,
    ResourceExhausted,
)


@dataclass(frozen=True)
class Limits:
    """Upload limits, each a server flag."""

    max_scene_bytes: int = 2 << 30  # encoded bytes of all arrays together
    max_array_bytes: int = 1 << 30  # decoded bytes of one array
    max_image_side: int = 8192  # pixels, either dimension
    max_concurrent_uploads: int = 8
    max_chunk_bytes: int = 4 << 20


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file, fsync and rename."""
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as handle:
        handle.write(data)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


class Upload:
    """One scene's upload in progress (held by one call at a time)."""

    def __init__(self, store: SceneStore, rig: str, manifest: pb.SceneManifest, folder: Path) -> None:
        self.store, self.rig, self.manifest, self.folder = store, rig, manifest, folder
        self.arrays = {a.name: a for a in manifest.arrays}
        self.scene_id = json.loads(manifest.scene_json)["id"]
        self.bytes_written = 0

    def received(self, name: str) -> int:
        part = self.folder / f"{name}.part"
        return part.stat().st_size if part.exists() else 0

    def write(self, chunk: pb.ArrayChunk) -> None:
        """Append a chunk; bytes already held are skipped, a gap is refused."""
        m = self.arrays.get(chunk.name)
        if m is None:
            raise InvalidArgument(f"chunk for array {chunk.name!r}, which the manifest does not declare")
        if len(chunk.data) > self.store.limits.max_chunk_bytes:
            limit = self.store.limits.max_chunk_bytes
            raise ResourceExhausted(f"chunk of {chunk.name}: {len(chunk.data)} bytes exceed --max-chunk-bytes {limit}")
        end = chunk.offset + len(chunk.data)
        if end > m.encoded_length:
            raise InvalidArgument(f"chunk of {chunk.name} ends at {end}, past its encoded_length {m.encoded_length}")
        held = self.received(chunk.name)
        if chunk.offset > held:
            raise FailedPrecondition(f"chunk of {chunk.name} starts at {chunk.offset}, but only {held} bytes are held")
        if end <= held:
            return
        with open(self.folder / f"{chunk.name}.part", "ab") as handle:
            handle.write(chunk.data[held - chunk.offset :])
        self.bytes_written += end - held

    def progress(self) -> list[pb.ArrayProgress]:
        return [
            pb.ArrayProgress(name=n, received=self.received(n), encoded_length=m.encoded_length)
            for n, m in self.arrays.items()
        ]

    def finish(self) -> Path:
        """Verify every array and publish the scene; FailedPrecondition if bytes are still missing."""
        missing = [
            f"{p.name} has {p.received} of {p.encoded_length} bytes"
            for p in self.progress()
            if p.received != p.encoded_length
        ]
        if missing:
            raise FailedPrecondition(f"upload of scene {self.scene_id} is incomplete: {'; '.join(missing)}; resume it")
        staging = self.folder / "scene"
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir()
        for name, m in self.arrays.items():
            part = self.folder / f"{name}.part"
            try:
                with open(part, "rb") as source, open(staging / name, "wb") as out:
                    np.lib.format.write_array_header_1_0(
                        out, {"descr": m.dtype, "fortran_order": False, "shape": tuple(m.shape)}
                    )
                    for block in decode_stream(m, source):
                        out.write(block)
                    out.flush()
                    os.fsync(out.fileno())
            except WireError as error:
                part.unlink(missing_ok=True)  # bad bytes: the rig must send this array again
                raise InvalidArgument(f"{error}; send {name} again") from None
        (staging / "scene.json").write_text(self.manifest.scene_json, encoding="utf-8")
        try:
            read_scene(staging)
        except SceneError as error:
            shutil.rmtree(self.folder)
            raise InvalidArgument(f"scene {self.scene_id}: {error}") from None
        write_atomic(staging / ".manifest.pb", self.manifest.SerializeToString(deterministic=True))
        final = self.store.scene_dir(self.rig, self.scene_id)
        final.parent.mkdir(parents=True, exist_ok=True)
        os.replace(staging, final)
        _fsync_dir(final.parent)
        shutil.rmtree(self.folder)
        return final


class SceneStore:
    def __init__(self, root: Path, limits: Limits = Limits()) -> None:
        self.root, self.limits = Path(root), limits
        self._lock = threading.Lock()
        self._active: set[tuple[str, str]] = set()

    def scene_dir(self, rig: str, scene_id: str) -> Path:
        return self.root / "scenes" / rig / scene_id

    def _upload_dir(self, rig: str, scene_id: str) -> Path:
        return self.root / "uploads" / rig / scene_id

    def held_manifest(self, rig: str, scene_id: str) -> pb.SceneManifest | None:
        path = self.scene_dir(rig, scene_id) / ".manifest.pb"
        return pb.SceneManifest.FromString(path.read_bytes()) if path.exists() else None

    def check_manifest(self, manifest: pb.SceneManifest) -> str:
        """Validate a manifest against scene.json and the limits; return the scene id."""
        try:
            info = parse_scene_info(json.loads(manifest.scene_json))
        except json.JSONDecodeError as error:
            raise InvalidArgument(f"manifest: scene_json is not valid JSON: {error}") from None
        except SceneError as error:
            raise InvalidArgument(f"manifest: {error}") from None
        files = {f.file for f in info.frames} | ({info.realsense.file} if info.realsense else set())
        names = [a.name for a in manifest.arrays]
        if len(set(names)) != len(names):
            raise InvalidArgument(f"manifest: array names must be distinct, got {names}")
        if set(names) != files:
            extra, absent = sorted(set(names) - files), sorted(files - set(names))
            raise InvalidArgument(f"manifest: arrays {extra} are not files of scene.json; files {absent} have no array")
        total = 0
        for m in manifest.arrays:
            try:
                check_array_manifest(m)
            except WireError as error:
                raise InvalidArgument(f"manifest: {error}") from None
            if m.byte_length > self.limits.max_array_bytes:
                raise ResourceExhausted(
                    f"array {m.name}: {m.byte_length} bytes exceed --max-array-bytes {self.limits.max_array_bytes}"
                )
            if any(d > self.limits.max_image_side for d in m.shape[:2]):
                raise ResourceExhausted(
                    f"array {m.name}: shape {list(m.shape)} exceeds --max-image-side {self.limits.max_image_side}"
                )
            total += m.encoded_length
        if total > self.limits.max_scene_bytes:
            raise ResourceExhausted(
                f"scene: {total} encoded bytes exceed --max-scene-bytes {self.limits.max_scene_bytes}"
            )
        return info.id

    def begin(self, rig: str, manifest: pb.SceneManifest) -> Upload | None:
        """Start or resume an upload; None when the identical scene is already held."""
        scene_id = self.check_manifest(manifest)
        held = self.held_manifest(rig, scene_id)
        if held is not None:
            if held.SerializeToString(deterministic=True) == manifest.SerializeToString(deterministic=True):
                return None
            raise AlreadyExists(f"scene {scene_id} is already held with other content; give the new scene a new id")
        with self._lock:
            if (rig, scene_id) in self._active:
                raise Aborted(f"scene {scene_id} is being uploaded by another call; retry when it ends")
            if len(self._active) >= self.limits.max_concurrent_uploads:
                raise ResourceExhausted(
                    f"{len(self._active)} uploads are in progress (--max-concurrent-uploads); retry shortly"
                )
            self._active.add((rig, scene_id))
        folder = self._upload_dir(rig, scene_id)
        stored = folder / "manifest.pb"
        encoded = manifest.SerializeToString(deterministic=True)
        if not stored.exists() or stored.read_bytes() != encoded:
            shutil.rmtree(folder, ignore_errors=True)  # a changed manifest restarts the (unacknowledged) upload
            folder.mkdir(parents=True)
            write_atomic(stored, encoded)
        return Upload(self, rig, manifest, folder)

    def end(self, upload: Upload) -> None:
        with self._lock:
            self._active.discard((upload.rig, upload.scene_id))

    def query(self, rig: str, scene_id: str) -> tuple[bool, list[pb.ArrayProgress]]:
        """(complete, per-array progress) of a scene."""
        held = self.held_manifest(rig, scene_id)
        if held is not None:
            return True, [
                pb.ArrayProgress(name=a.name, received=a.encoded_length, encoded_length=a.encoded_length)
                for a in held.arrays
            ]
        stored = self._upload_dir(rig, scene_id) / "manifest.pb"
        if not stored.exists():
            raise NotFound(f"scene {scene_id} is neither held nor being uploaded")
        upload = Upload(self, rig, pb.SceneManifest.FromString(stored.read_bytes()), stored.parent)
        return False, upload.progress()

    def require_scene(self, rig: str, scene_id: str) -> Path:
        folder = self.scene_dir(rig, scene_id)
        if not (folder / ".manifest.pb").exists():
            raise NotFound(f"scene {scene_id} is not held; upload it first")
        return folder
