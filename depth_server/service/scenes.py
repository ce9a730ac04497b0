"""The server's scene store: resumable uploads staged on disk, verified, then published atomically.

    DATA/uploads/<rig>/<scene id>/manifest.pb, <array>.part   encoded bytes as they arrive
    DATA/scenes/<rig>/<scene id>/scene.json, *.npy, .manifest.pb   verified scenes, never overwritten

Bytes are appended as they arrive, so what a restarted server holds is exactly what QueryUpload
reports. Every limit is checked from the manifest, before any byte is stored: the bytes a scene
takes on disk, its number of arrays, the rig's quota and the disk's free space. Every path is built
from validated names (:mod:`defocus_common.ids`) and checked again to stay under the data directory.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import threading
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from defocus_common.documents import parse_json
from defocus_common.files import fsync_dir, write_atomic
from defocus_common.ids import RigName, SceneId, path_under, shown
from defocus_common.scene import SceneError, check_depth_values, check_frame_values, parse_scene_info, read_scene
from defocus_common.wire import CHUNK_BYTES, ArrayDecoder, ArraySpec, Manifest, WireError, check_array_manifest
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

    max_scene_bytes: int = 4 << 30  # disk bytes of one scene while it uploads: decoded arrays + their encoded copies
    max_array_bytes: int = 1 << 30  # decoded bytes of one array
    max_image_side: int = 8192  # pixels, either dimension
    max_concurrent_uploads: int = 8
    max_rig_uploads: int = 2  # upload streams of one rig at once: the others keep slots of their own
    min_upload_bytes_per_s: int = 16 << 10  # a stream slower than this over UPLOAD_RATE_WINDOW_S is closed
    max_chunk_bytes: int = 4 << 20
    max_arrays: int = 16  # arrays of one scene (its frames and the RealSense depth)
    max_rig_bytes: int = 100 << 30  # disk bytes of one rig's scenes (held and uploading) and results
    min_free_bytes: int = 256 << 20  # free space always left on the data disk
    max_scene_json_bytes: int = 1 << 20


@dataclass(frozen=True)
class ArrayHeld:
    """Encoded bytes of one array the server holds, of the ``encoded_length`` its manifest declares."""

    name: str
    received: int
    encoded_length: int


@dataclass(frozen=True)
class UploadState:
    """What the server holds of a scene: complete or not, each array's bytes, and the manifest's digest."""

    scene_id: SceneId
    complete: bool
    arrays: tuple[ArrayHeld, ...]
    manifest_sha256: str


def tree_bytes(folder: Path) -> int:
    """Bytes of every file under ``folder`` (0 where it is missing)."""
    total = 0
    for parent, _, files in os.walk(folder):
        for name in files:
            try:
                total += os.lstat(os.path.join(parent, name)).st_size
            except FileNotFoundError:  # published or removed meanwhile
                pass
    return total


class _ArrayWriter:
    """One array of an upload: its part file (encoded, for resuming) and its decoded .npy.

    Appending is synchronous; decoding runs on a worker thread of its own, in order, at most
    ``IN_FLIGHT`` chunks behind (bounded memory), so receiving and verifying overlap. An error of the
    decoder surfaces at the next append or at close.
    """

    IN_FLIGHT = 4

    def __init__(self, m: ArraySpec, folder: Path, check) -> None:
        self.m = m
        self.part_path, self.npy_path = folder / f"{m.name}.part", folder / "scene" / m.name
        held = self.part_path.stat().st_size if self.part_path.exists() else 0
        self.npy = open(self.npy_path, "wb")
        np.lib.format.write_array_header_1_0(
            self.npy, {"descr": m.dtype, "fortran_order": False, "shape": tuple(m.shape)}
        )
        self.decoder = ArrayDecoder(m, self.npy.write, check)
        self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"decode-{m.name}")
        self.pending: deque[Future] = deque()
        try:
            with open(self.part_path, "ab+") as part:  # catch up on the bytes held since an earlier call
                part.seek(0)
                while block := part.read(CHUNK_BYTES):
                    self.decoder.feed(block)
        except BaseException:
            self.discard(keep_part=True)
            raise
        self.held = held
        self.part = open(self.part_path, "ab")

    def append(self, data: bytes) -> None:
        self.part.write(data)
        self.part.flush()  # in the kernel's hands: survives the process being killed
        self.held += len(data)
        self.pending.append(self.pool.submit(self.decoder.feed, data))
        while len(self.pending) > self.IN_FLIGHT or (self.pending and self.pending[0].done()):
            self.pending.popleft().result()

    def _drain(self) -> None:
        while self.pending:
            self.pending.popleft().result()

    def close(self) -> None:
        self.part.close()
        self._drain()
        self.pool.shutdown()
        self.decoder.close()
        self.npy.flush()
        os.fsync(self.npy.fileno())
        self.npy.close()

    def discard(self, keep_part: bool) -> None:
        for future in self.pending:
            future.cancel()
        self.pool.shutdown(wait=True)
        self.pending.clear()
        for handle in (getattr(self, "part", None), self.npy):
            try:
                if handle is not None:
                    handle.close()
            except OSError:  # a full disk: what reached the file is a prefix, and resuming reads just that
                pass
        if not keep_part:
            self.part_path.unlink(missing_ok=True)


class Upload:
    """One scene's upload in progress (held by one call at a time). Arrays are decoded and checked
    while they arrive, so a bad array fails at its first bad byte and finishing is cheap."""

    def __init__(self, store: SceneStore, rig: str, manifest: Manifest, folder: Path) -> None:
        self.store, self.rig, self.manifest, self.folder = store, rig, manifest, folder
        self.arrays = {a.name: a for a in manifest.arrays}
        info = parse_scene_info(parse_json(manifest.scene_json, "manifest: scene_json", SceneError))
        self.scene_id = info.id
        self.depth_file = info.realsense.file if info.realsense else None
        self.bytes_written = 0
        self.writers: dict[str, _ArrayWriter] = {}

    def _checker(self, name: str):
        if name == self.depth_file:
            return lambda values: check_depth_values(values, f"realsense depth {name}")
        return lambda values: check_frame_values(values, f"frame {name}")

    def _writer(self, name: str) -> _ArrayWriter:
        if name not in self.writers:
            (self.folder / "scene").mkdir(exist_ok=True)
            self.writers[name] = self._guard(
                name, lambda: _ArrayWriter(self.arrays[name], self.folder, self._checker(name))
            )
        return self.writers[name]

    def _guard(self, name: str, action):
        """Run ``action``; bad bytes or values drop the array's bytes so that the rig sends it again."""
        try:
            return action()
        except (WireError, SceneError) as error:
            writer = self.writers.pop(name, None)
            if writer is not None:
                writer.discard(keep_part=False)
            else:
                (self.folder / f"{name}.part").unlink(missing_ok=True)
            raise InvalidArgument(f"{error}; send {name} again") from None

    def resume(self) -> None:
        """Re-decode the bytes an earlier call left (here, off the event loop) so that new chunks follow on."""
        for name in self.arrays:
            if (self.folder / f"{name}.part").exists():
                self._writer(name)

    def received(self, name: str) -> int:
        if name in self.writers:
            return self.writers[name].held
        part = self.folder / f"{name}.part"
        return part.stat().st_size if part.exists() else 0

    def write(self, name: str, offset: int, data: bytes) -> None:
        """Append ``data``, the encoded bytes of array ``name`` from byte ``offset``; bytes already held are
        skipped, a gap is refused."""
        m = self.arrays.get(name)
        if m is None:
            raise InvalidArgument(f"chunk for array {shown(name)}, which the manifest does not declare")
        if len(data) > self.store.limits.max_chunk_bytes:
            limit = self.store.limits.max_chunk_bytes
            raise ResourceExhausted(f"chunk of {name}: {len(data)} bytes exceed --max-chunk-bytes {limit}")
        end = offset + len(data)
        if end > m.encoded_length:
            raise InvalidArgument(f"chunk of {name} ends at {end}, past its encoded_length {m.encoded_length}")
        writer = self._writer(name)
        if offset > writer.held:
            raise FailedPrecondition(f"chunk of {name} starts at {offset}, but only {writer.held} bytes are held")
        if end <= writer.held:
            return
        new = data[writer.held - offset :]
        self._guard(name, lambda: writer.append(new))
        self.bytes_written += len(new)

    def progress(self) -> tuple[ArrayHeld, ...]:
        return tuple(ArrayHeld(n, self.received(n), m.encoded_length) for n, m in self.arrays.items())

    def close(self) -> None:
        """End this call's hold on the upload; what arrived stays for a later call."""
        for writer in self.writers.values():
            writer.discard(keep_part=True)
        self.writers.clear()

    def __enter__(self) -> Upload:
        return self

    def __exit__(self, *exc: object) -> None:
        self.store.end(self)

    def finish(self) -> Path:
        """Verify every array and publish the scene; FailedPrecondition if bytes are still missing."""
        missing = [
            f"{p.name} has {p.received} of {p.encoded_length} bytes"
            for p in self.progress()
            if p.received != p.encoded_length
        ]
        if missing:
            raise FailedPrecondition(f"upload of scene {self.scene_id} is incomplete: {'; '.join(missing)}; resume it")
        for name in self.arrays:
            writer = self._writer(name)
            self._guard(name, writer.close)
            self.writers.pop(name)
        staging = self.folder / "scene"
        (staging / "scene.json").write_text(self.manifest.scene_json, encoding="utf-8")
        try:
            read_scene(staging, mmap=True, values=False)  # every value was checked as it arrived
        except SceneError as error:
            shutil.rmtree(self.folder)
            raise InvalidArgument(f"scene {self.scene_id}: {error}") from None
        write_atomic(staging / ".manifest.pb", self.manifest.to_bytes())
        final = self.store.scene_dir(self.rig, self.scene_id)
        final.parent.mkdir(parents=True, exist_ok=True)
        os.replace(staging, final)
        fsync_dir(final.parent)
        shutil.rmtree(self.folder)  # a crash before this leaves debris that the next start removes
        return final


class SceneStore:
    def __init__(self, root: Path, limits: Limits = Limits()) -> None:
        self.root, self.limits = Path(root).absolute(), limits
        self.root.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._active: set[tuple[str, str]] = set()
        self.result_bytes: Callable[[str], int] = lambda rig: 0
        """Disk bytes of a rig's job results (the job queue installs its count): part of the rig's quota."""
        self.sweep()

    def scene_dir(self, rig: RigName, scene_id: SceneId) -> Path:
        return path_under(self.root, "scenes", RigName(rig), SceneId(scene_id))

    def scene_ids(self, rig: RigName) -> list[str]:
        """The rig's published scenes, by id."""
        folder = self.root / "scenes" / RigName(rig)
        return sorted(p.name for p in folder.iterdir() if p.is_dir()) if folder.is_dir() else []

    def _upload_dir(self, rig: RigName, scene_id: SceneId) -> Path:
        return path_under(self.root, "uploads", RigName(rig), SceneId(scene_id))

    def sweep(self) -> None:
        """Remove what a killed server left behind: upload folders of scenes already published (killed between
        the publish and the clean-up) and upload folders that never got their manifest."""
        uploads = self.root / "uploads"
        for folder in uploads.glob("*/*") if uploads.is_dir() else ():
            if not folder.is_dir():
                continue
            published = (self.root / "scenes" / folder.parent.name / folder.name / ".manifest.pb").exists()
            if published or not (folder / "manifest.pb").exists():
                shutil.rmtree(folder, ignore_errors=True)

    def held_manifest(self, rig: RigName, scene_id: SceneId) -> Manifest | None:
        path = self.scene_dir(rig, scene_id) / ".manifest.pb"
        return Manifest.from_bytes(path.read_bytes()) if path.exists() else None

    def check_manifest(self, manifest: Manifest) -> SceneId:
        """Validate a manifest against scene.json and the limits; return the scene id."""
        limits = self.limits
        if len(manifest.scene_json.encode("utf-8", "surrogatepass")) > limits.max_scene_json_bytes:
            raise InvalidArgument(f"manifest: scene_json exceeds {limits.max_scene_json_bytes} bytes")
        if len(manifest.arrays) > limits.max_arrays:
            raise ResourceExhausted(f"manifest: {len(manifest.arrays)} arrays exceed --max-arrays {limits.max_arrays}")
        try:
            info = parse_scene_info(parse_json(manifest.scene_json, "scene_json", SceneError))
        except SceneError as error:
            raise InvalidArgument(f"manifest: {error}") from None
        files = {f.file for f in info.frames} | ({info.realsense.file} if info.realsense else set())
        names = [a.name for a in manifest.arrays]
        if len(set(names)) != len(names):
            raise InvalidArgument(f"manifest: array names must be distinct, got {shown(names)}")
        if set(names) != files:
            extra, absent = sorted(set(names) - files), sorted(files - set(names))
            raise InvalidArgument(
                f"manifest: arrays {shown(extra)} are not files of scene.json; files {shown(absent)} have no array"
            )
        for m in manifest.arrays:
            try:
                check_array_manifest(m)
            except WireError as error:
                raise InvalidArgument(f"manifest: {error}") from None
            if m.byte_length > limits.max_array_bytes:
                raise ResourceExhausted(
                    f"array {m.name}: {m.byte_length} bytes exceed --max-array-bytes {limits.max_array_bytes}"
                )
            if any(d > limits.max_image_side for d in m.shape[:2]):
                raise ResourceExhausted(
                    f"array {m.name}: shape {list(m.shape)} exceeds --max-image-side {limits.max_image_side}"
                )
        total = manifest.disk_bytes()
        if total > limits.max_scene_bytes:
            raise ResourceExhausted(
                f"scene: {total} bytes on disk (decoded arrays + encoded copies) exceed --max-scene-bytes "
                f"{limits.max_scene_bytes}"
            )
        return info.id

    def _rig_bytes(self, rig: RigName, besides: SceneId) -> int:
        """Disk the rig takes: its held scenes as stored, its other uploads as their manifests declare, and its
        jobs' results (:attr:`result_bytes`)."""
        total = tree_bytes(self.root / "scenes" / rig) + self.result_bytes(str(rig))
        uploads = self.root / "uploads" / rig
        for stored in uploads.glob("*/manifest.pb") if uploads.is_dir() else ():
            if stored.parent.name != besides:
                try:
                    total += Manifest.from_bytes(stored.read_bytes()).disk_bytes()
                except (OSError, WireError):
                    total += tree_bytes(stored.parent)
        return total

    def check_result_room(self, rig: str, scene_id: SceneId) -> None:
        """Refuse (ResourceExhausted) a job of ``rig`` on ``scene_id`` whose result the rig's quota or the data disk
        cannot take; a result is taken to need twice the scene's bytes (its maps, point cloud and report)."""
        needed = 2 * tree_bytes(self.scene_dir(RigName(rig), scene_id))
        self._check_room(RigName(rig), scene_id, needed, "a result")

    def _check_space(self, rig: RigName, scene_id: SceneId, manifest: Manifest) -> None:
        self._check_room(rig, scene_id, manifest.disk_bytes(), "this scene")

    def _check_room(self, rig: RigName, scene_id: SceneId, needed: int, what: str) -> None:
        """ResourceExhausted unless ``needed`` more bytes (``what`` takes them) fit the rig's quota and leave
        --min-free-bytes free on the data disk."""
        used = self._rig_bytes(rig, scene_id)
        if used + needed > self.limits.max_rig_bytes:
            raise ResourceExhausted(
                f"rig {rig} holds {used} bytes of scenes and results; {what} needs {needed} more, over "
                f"--max-rig-bytes {self.limits.max_rig_bytes} (ask the operator to remove old scenes or results)"
            )
        free = shutil.disk_usage(self.root).free
        if free < needed + self.limits.min_free_bytes:
            raise ResourceExhausted(
                f"the server's data disk is full for {what}: {free / 2**20:.1f} MiB free, {what} needs "
                f"{needed / 2**20:.1f} MiB and {self.limits.min_free_bytes / 2**20:.0f} MiB stay free; retry when the "
                "operator has made room"
            )

    def begin(self, rig: RigName, manifest: Manifest) -> tuple[SceneId, Upload | None]:
        """Validate the manifest and start or resume its upload: (scene id, the upload), the upload None when
        the identical scene is already held. It holds one of --max-concurrent-uploads slots until it is
        closed (use it as a context manager)."""
        scene_id = self.check_manifest(manifest)
        held = self.held_manifest(rig, scene_id)
        if held is not None:
            if held == manifest:
                shutil.rmtree(self._upload_dir(rig, scene_id), ignore_errors=True)  # a crash's leftovers
                return scene_id, None
            raise AlreadyExists(f"scene {scene_id} is already held with other content; give the new scene a new id")
        with self._slot(rig, scene_id):
            folder = self._upload_dir(rig, scene_id)
            stored = folder / "manifest.pb"
            encoded = manifest.to_bytes()
            if not stored.exists() or stored.read_bytes() != encoded:
                self._check_space(rig, scene_id, manifest)
                shutil.rmtree(folder, ignore_errors=True)  # a changed manifest restarts the (unacknowledged) upload
                folder.mkdir(parents=True)
                write_atomic(stored, encoded)
            upload = Upload(self, rig, manifest, folder)
            try:
                upload.resume()
            except BaseException:
                upload.close()
                raise
        return scene_id, upload

    @contextlib.contextmanager
    def _slot(self, rig: RigName, scene_id: SceneId) -> Iterator[None]:
        """Take an upload slot; it is given back if the block fails, and kept (for :meth:`end`) if it succeeds."""
        key = (str(rig), str(scene_id))
        with self._lock:
            if key in self._active:
                raise Aborted(f"scene {scene_id} is being uploaded by another call; retry when it ends")
            if len(self._active) >= self.limits.max_concurrent_uploads:
                raise ResourceExhausted(
                    f"{len(self._active)} uploads are in progress (--max-concurrent-uploads); retry shortly"
                )
            own = sum(1 for active_rig, _ in self._active if active_rig == key[0])
            if own >= self.limits.max_rig_uploads:
                raise ResourceExhausted(
                    f"rig {rig} has {own} uploads in progress (--max-rig-uploads {self.limits.max_rig_uploads}); "
                    "retry when one has ended"
                )
            self._active.add(key)
        try:
            yield
        except BaseException:
            with self._lock:
                self._active.discard(key)
            raise

    def end(self, upload: Upload) -> None:
        try:
            upload.close()
        finally:
            with self._lock:
                self._active.discard((str(upload.rig), str(upload.scene_id)))

    def query(self, rig: RigName, scene_id: SceneId) -> UploadState:
        """Whether the scene is complete, the bytes held of each array, and which manifest they belong to."""
        held = self.held_manifest(rig, scene_id)
        if held is not None:
            arrays = tuple(ArrayHeld(a.name, a.encoded_length, a.encoded_length) for a in held.arrays)
            return UploadState(scene_id, True, arrays, held.digest())
        stored = self._upload_dir(rig, scene_id) / "manifest.pb"
        if not stored.exists():
            raise NotFound(f"scene {scene_id} is neither held nor being uploaded")
        manifest = Manifest.from_bytes(stored.read_bytes())
        upload = Upload(self, rig, manifest, stored.parent)
        return UploadState(scene_id, False, upload.progress(), manifest.digest())

    def require_scene(self, rig: RigName, scene_id: SceneId) -> Path:
        folder = self.scene_dir(rig, scene_id)
        if not (folder / ".manifest.pb").exists():
            raise NotFound(f"scene {scene_id} is not held; upload it first")
        return folder
