"""What travels over gRPC besides the protocol itself: array encoding, checksums, solve options.

Both sides import this module: the agent to encode, the server to decode and check. Arrays travel as
their raw row-major bytes (explicit dtype with byte order), zstd-compressed, one frame per array.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import zstandard
from google.protobuf import json_format

from defocus.v1 import depth_service_pb2 as pb
from defocus_common.errors import InputError
from defocus_common.ids import shown
from defocus_common.solve_options import EVAL_RANGE_M, SolveOptions, SolveRequest

ARRAY_DTYPES = ("<f4",)
CHUNK_BYTES = 1 << 20
ZSTD_LEVEL = 3
MAX_ZSTD_WINDOW = 1 << 25  # decoder refuses frames asking for larger windows (bounded memory)


class WireError(InputError):
    """Bytes or a manifest that do not match what they claim; the message names the array."""


@dataclass(frozen=True)
class EncodedArray:
    manifest: pb.ArrayManifest
    data: bytes


def encode_array(name: str, array: np.ndarray) -> EncodedArray:
    """The manifest and zstd-encoded bytes of ``array`` (float32, row-major, little-endian)."""
    if array.dtype != np.float32:
        raise WireError(f"array {name}: only float32 arrays travel, got {array.dtype}")
    raw = np.ascontiguousarray(array, dtype="<f4").tobytes()
    data = zstandard.ZstdCompressor(level=ZSTD_LEVEL).compress(raw)
    manifest = pb.ArrayManifest(
        name=name,
        dtype="<f4",
        shape=list(array.shape),
        byte_length=len(raw),
        sha256=hashlib.sha256(raw).hexdigest(),
        codec=pb.CODEC_ZSTD,
        encoded_length=len(data),
    )
    return EncodedArray(manifest, data)


def manifest_digest(manifest: pb.SceneManifest) -> str:
    """sha256 of a scene manifest serialised deterministically: which upload a server's bytes belong to."""
    return hashlib.sha256(manifest.SerializeToString(deterministic=True)).hexdigest()


def check_array_manifest(m: pb.ArrayManifest) -> None:
    """Internal consistency of one array's manifest (dtype, shape, lengths, digest form)."""
    if m.dtype not in ARRAY_DTYPES:
        raise WireError(f"array {m.name}: dtype must be one of {ARRAY_DTYPES}, got {shown(m.dtype)}")
    if not m.shape or any(d == 0 for d in m.shape):
        raise WireError(f"array {m.name}: shape must have positive dimensions, got {list(m.shape)}")
    expected = math.prod(m.shape) * np.dtype(m.dtype).itemsize
    if m.byte_length != expected:
        raise WireError(f"array {m.name}: byte_length {m.byte_length} ≠ {expected} for shape {list(m.shape)} {m.dtype}")
    if len(m.sha256) != 64 or any(ch not in "0123456789abcdef" for ch in m.sha256):
        raise WireError(f"array {m.name}: sha256 must be 64 lowercase hex digits")
    if m.codec not in (pb.CODEC_NONE, pb.CODEC_ZSTD):
        raise WireError(f"array {m.name}: unknown codec {m.codec}")
    if m.codec == pb.CODEC_NONE and m.encoded_length != m.byte_length:
        raise WireError(f"array {m.name}: with codec NONE encoded_length must equal byte_length")
    if m.encoded_length == 0:
        raise WireError(f"array {m.name}: encoded_length must be > 0")


class ArrayDecoder:
    """Decode one array's encoded bytes as they arrive, in order, with bounded memory.

    Decoded blocks go to ``sink``; ``check`` (optional) sees every decoded value, block by block,
    as a numpy array of the manifest's dtype. A zstd frame that decodes past ``byte_length`` (a
    decompression bomb) fails as soon as it does; :meth:`close` checks the length and the sha256.
    Raises :class:`WireError` naming the array.
    """

    def __init__(
        self, m: pb.ArrayManifest, sink: Callable[[bytes], object], check: Callable[[np.ndarray], None] | None = None
    ) -> None:
        self.m, self.sink, self.check = m, sink, check
        self.total = 0
        self.digest = hashlib.sha256()
        self.itemsize = np.dtype(m.dtype).itemsize
        self.pending = b""
        self.writer = None
        if m.codec == pb.CODEC_ZSTD:
            decoder = zstandard.ZstdDecompressor(max_window_size=MAX_ZSTD_WINDOW)
            self.writer = decoder.stream_writer(self, write_size=CHUNK_BYTES, closefd=False)

    def write(self, block: bytes) -> int:  # called by the zstd stream writer with decoded bytes
        self.total += len(block)
        if self.total > self.m.byte_length:
            raise WireError(f"array {self.m.name}: decodes past its declared byte_length {self.m.byte_length}")
        self.digest.update(block)
        if self.check is not None:
            joined = self.pending + block
            usable = len(joined) // self.itemsize * self.itemsize
            self.check(np.frombuffer(joined[:usable], dtype=self.m.dtype))
            self.pending = joined[usable:]
        self.sink(block)
        return len(block)

    def feed(self, data: bytes) -> None:
        """Decode the next encoded bytes of the array."""
        try:
            if self.writer is None:
                self.write(data)
            else:
                self.writer.write(data)
        except zstandard.ZstdError as error:
            raise WireError(f"array {self.m.name}: not a valid zstd frame ({error})") from None

    def close(self) -> None:
        """All encoded bytes were fed: check the decoded length and digest."""
        if self.writer is not None:
            try:
                self.writer.flush()
            except zstandard.ZstdError as error:
                raise WireError(f"array {self.m.name}: not a valid zstd frame ({error})") from None
        if self.total != self.m.byte_length:
            raise WireError(
                f"array {self.m.name}: decodes to {self.total} bytes, its manifest says {self.m.byte_length}"
            )
        if self.digest.hexdigest() != self.m.sha256:
            raise WireError(f"array {self.m.name}: sha256 of the decoded bytes does not match the manifest")


def request_to_proto(request: SolveRequest) -> pb.SolveOptions:
    """The wire form of a solve request (the server's own Marigold weights are used, never a path): every
    :class:`SolveOptions` field that is set, under its own name."""
    message = pb.SolveOptions(
        prior=request.prior, eval_min_m=request.eval_range_m[0], eval_max_m=request.eval_range_m[1]
    )
    for f in fields(SolveOptions):
        value = getattr(request.options, f.name)
        if value is not None:
            setattr(message, f.name, value)
    if request.processing_resolution is not None:
        message.processing_resolution = request.processing_resolution
    if request.blurred == "all":
        message.blurred_all = True
    elif request.blurred is not None:
        message.blurred_f_numbers.extend(request.blurred)
    if request.blurred_weights is not None:
        message.blurred_weights.extend(request.blurred_weights)
    return message


def request_from_proto(message: pb.SolveOptions, marigold: str | None = None) -> SolveRequest:
    """A SolveRequest from the wire; unset fields take the defaults. ValueError names a bad field."""
    values = {f.name: getattr(message, f.name) for f in fields(SolveOptions) if message.HasField(f.name)}
    if message.blurred_all and message.blurred_f_numbers:
        raise WireError("options: blurred_all and blurred_f_numbers exclude each other")
    blurred = "all" if message.blurred_all else (tuple(message.blurred_f_numbers) or None)
    lo, hi = EVAL_RANGE_M
    return SolveRequest(
        options=SolveOptions(**values),
        prior=message.prior if message.HasField("prior") else "none",
        marigold=marigold,
        processing_resolution=message.processing_resolution if message.HasField("processing_resolution") else None,
        blurred=blurred,
        blurred_weights=tuple(message.blurred_weights) or None,
        eval_range_m=(
            message.eval_min_m if message.HasField("eval_min_m") else lo,
            message.eval_max_m if message.HasField("eval_max_m") else hi,
        ),
    )


def request_to_json(request: SolveRequest) -> dict[str, Any]:
    """A solve request as JSON (the wire message's JSON mapping, field names as in the .proto): how the job
    queue records it, so a record reads the same whichever version wrote it."""
    return json_format.MessageToDict(request_to_proto(request), preserving_proto_field_name=True)


def request_from_json(doc: dict[str, Any], marigold: str | None = None) -> SolveRequest:
    """:func:`request_to_json`'s inverse; ValueError names a bad field."""
    try:
        message = json_format.ParseDict(doc, pb.SolveOptions())
    except json_format.ParseError as error:
        raise WireError(f"options: {error}") from None
    return request_from_proto(message, marigold)
