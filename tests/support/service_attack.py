"""Helpers for attacking the service: raw stubs, hand-made scenes and manifests, a small disk."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path

import grpc
import numpy as np
import pytest

from defocus.v1 import depth_service_pb2 as pb
from defocus.v1 import depth_service_pb2_grpc as pb_grpc
from defocus_common.wire import EncodedArray, encode_array

TOKENS = {"rig-a": "a" * 24, "rig-b": "b" * 24}


def write_secret(path: Path, text: str) -> Path:
    """A token file as its owner keeps it: readable and writable by them alone (0600)."""
    path.write_text(text)
    path.chmod(0o600)
    return path


def write_tokens(path: Path, tokens: dict[str, str] = TOKENS) -> Path:
    return write_secret(path, "".join(f"{rig} {token}\n" for rig, token in tokens.items()))


def auth(rig: str) -> tuple[tuple[str, str], ...]:
    return (("authorization", f"Bearer {TOKENS[rig]}"),)


@contextlib.contextmanager
def raw_stub(target: str) -> Iterator[pb_grpc.DepthServiceStub]:
    with grpc.insecure_channel(target) as channel:
        yield pb_grpc.DepthServiceStub(channel)


def code_of(call) -> tuple[grpc.StatusCode, str]:
    with pytest.raises(grpc.RpcError) as info:
        call()
    return info.value.code(), info.value.details() or ""


def encoded_scene(scene_dir: Path, **changes) -> tuple[pb.SceneManifest, dict[str, EncodedArray]]:
    """The manifest and encoded arrays of a scene directory, with ``changes`` applied to its scene.json."""
    doc = json.loads((scene_dir / "scene.json").read_text())
    doc.update(changes)
    names = [f["file"] for f in doc["frames"]] + ([doc["realsense"]["file"]] if doc.get("realsense") else [])
    arrays = {n: encode_array(n, np.load(scene_dir / n)) for n in names}
    return pb.SceneManifest(scene_json=json.dumps(doc), arrays=[a.manifest.to_proto() for a in arrays.values()]), arrays


def chunks(arrays: dict[str, EncodedArray], only: tuple[str, ...] | None = None) -> list[pb.UploadChunk]:
    return [
        pb.UploadChunk(chunk=pb.ArrayChunk(name=name, offset=0, data=array.data))
        for name, array in arrays.items()
        if only is None or name in only
    ]


def upload(stub, manifest: pb.SceneManifest, messages, metadata=(), timeout: float = 30) -> pb.UploadReply:
    return stub.UploadScene(iter([pb.UploadChunk(manifest=manifest), *messages]), timeout=timeout, metadata=metadata)


def files_under(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}


@contextlib.contextmanager
def small_disk(folder: Path, size_mb: int) -> Iterator[Path]:
    """A tmpfs of ``size_mb`` MiB mounted at ``folder`` (a real ENOSPC); skips where mounting is not allowed."""
    folder.mkdir(parents=True, exist_ok=True)
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size_mb}m", "tmpfs", str(folder)], capture_output=True, text=True
    )
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here ({mounted.stderr.strip()}); the injected-error tests still run")
    try:
        yield folder
    finally:
        subprocess.run(["umount", "-l", str(folder)], capture_output=True)


def fill_disk(folder: Path) -> Path:
    """Write a filler file until the disk holding ``folder`` is full; return it (delete it to free the space)."""
    filler = folder / "filler"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    try:
        for size in (1 << 20, 1 << 12, 1):
            with contextlib.suppress(OSError):
                while True:
                    os.write(fd, bytes(size))
    finally:
        os.close(fd)
    assert shutil.disk_usage(folder).free < (1 << 12)
    return filler
