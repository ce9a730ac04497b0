"""What travels over gRPC besides the protocol itself: array encoding, checksums, solve options.

Both sides import this module: the agent to encode, the server to decode and check. Arrays travel as
their raw row-major bytes (explicit dtype with byte order), zstd-compressed, one frame per array.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import zstandard
from google.protobuf import json_format
from google.protobuf.message import DecodeError

from defocus.v1 import depth_service_pb2 as pb
from defocus_common.errors import InputError
from defocus_common.ids import shown
from defocus_common.results import ResultSummary
from defocus_common.solve_options import EVAL_RANGE_M, SolveOptions, SolveRequest

ARRAY_DTYPES = ("<f4",)
CHUNK_BYTES = 1 << 20
ZSTD_LEVEL = 3
MAX_ZSTD_WINDOW = 1 << 25  # decoder refuses frames asking for larger windows (bounded memory)


class WireError(InputError):
    """Bytes or a manifest that do not match what they claim; the message names the array."""


_CODECS = {pb.CODEC_NONE: "none", pb.CODEC_ZSTD: "zstd"}
CODECS = tuple(_CODECS.values())


@dataclass(frozen=True)
class ArraySpec:
    """What a scene's manifest says of one array: ``byte_length`` decoded bytes of ``dtype`` in ``shape``
    (row-major) with their ``sha256``, sent as ``encoded_length`` bytes of ``codec`` ("none" or "zstd")."""

    name: str
    dtype: str
    shape: tuple[int, ...]
    byte_length: int
    sha256: str
    codec: str
    encoded_length: int

    @classmethod
    def from_proto(cls, m: pb.ArrayManifest) -> ArraySpec:
        codec = _CODECS.get(m.codec, f"unknown ({m.codec})")
        return cls(m.name, m.dtype, tuple(m.shape), m.byte_length, m.sha256, codec, m.encoded_length)

    def to_proto(self) -> pb.ArrayManifest:
        codec = {name: value for value, name in _CODECS.items()}.get(self.codec, pb.CODEC_UNSPECIFIED)
        return pb.ArrayManifest(
            name=self.name,
            dtype=self.dtype,
            shape=list(self.shape),
            byte_length=self.byte_length,
            sha256=self.sha256,
            codec=codec,
            encoded_length=self.encoded_length,
        )


@dataclass(frozen=True)
class Manifest:
    """A scene's manifest: its scene.json document and every array's :class:`ArraySpec`."""

    scene_json: str
    arrays: tuple[ArraySpec, ...]

    @classmethod
    def from_proto(cls, m: pb.SceneManifest) -> Manifest:
        return cls(m.scene_json, tuple(ArraySpec.from_proto(a) for a in m.arrays))

    def to_proto(self) -> pb.SceneManifest:
        return pb.SceneManifest(scene_json=self.scene_json, arrays=[a.to_proto() for a in self.arrays])

    def to_bytes(self) -> bytes:
        """The wire message serialised deterministically: how the server stores a manifest."""
        return self.to_proto().SerializeToString(deterministic=True)

    @classmethod
    def from_bytes(cls, data: bytes) -> Manifest:
        """:meth:`to_bytes`'s inverse; WireError if the bytes are not a manifest."""
        try:
            return cls.from_proto(pb.SceneManifest.FromString(data))
        except DecodeError as error:
            raise WireError(f"manifest: not a SceneManifest message ({error})") from None

    def digest(self) -> str:
        """sha256 of :meth:`to_bytes`: which upload a server's bytes belong to (QueryUpload's manifest_sha256)."""
        return hashlib.sha256(self.to_bytes()).hexdigest()

    def disk_bytes(self) -> int:
        """The most disk the scene's upload takes: every array decoded, plus its encoded bytes until published."""
        return sum(a.byte_length + a.encoded_length for a in self.arrays)


@dataclass(frozen=True)
class EncodedArray:
    manifest: ArraySpec
    data: bytes


def encode_array(name: str, array: np.ndarray) -> EncodedArray:
    """The manifest and zstd-encoded bytes of ``array`` (float32, row-major, little-endian)."""
    if array.dtype != np.float32:
        raise WireError(f"array {name}: only float32 arrays travel, got {array.dtype}")
    raw = np.ascontiguousarray(array, dtype="<f4").tobytes()
    data = zstandard.ZstdCompressor(level=ZSTD_LEVEL).compress(raw)
    spec = ArraySpec(name, "<f4", tuple(array.shape), len(raw), hashlib.sha256(raw).hexdigest(), "zstd", len(data))
    return EncodedArray(spec, data)


def check_array_manifest(m: ArraySpec) -> None:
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
    if m.codec not in CODECS:
        raise WireError(f"array {m.name}: codec must be one of {CODECS}, got {m.codec}")
    if m.codec == "none" and m.encoded_length != m.byte_length:
        raise WireError(f"array {m.name}: with codec none encoded_length must equal byte_length")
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
        self, m: ArraySpec, sink: Callable[[bytes], object], check: Callable[[np.ndarray], None] | None = None
    ) -> None:
        self.m, self.sink, self.check = m, sink, check
        self.total = 0
        self.digest = hashlib.sha256()
        self.itemsize = np.dtype(m.dtype).itemsize
        self.pending = b""
        self.writer = None
        if m.codec == "zstd":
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
    else:
        message.blurred_f_numbers.extend(request.blurred)
    if request.blurred_weights is not None:
        message.blurred_weights.extend(request.blurred_weights)
    return message


def request_from_proto(message: pb.SolveOptions, marigold: str | None = None) -> SolveRequest:
    """A SolveRequest from the wire; unset fields take the defaults. ValueError names a bad field."""
    values = {f.name: getattr(message, f.name) for f in fields(SolveOptions) if message.HasField(f.name)}
    if message.blurred_all and message.blurred_f_numbers:
        raise WireError("options: blurred_all and blurred_f_numbers exclude each other")
    blurred = tuple(message.blurred_f_numbers) or "all"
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


def summary_to_proto(summary: ResultSummary) -> pb.ResultMetadata:
    message = pb.ResultMetadata(
        final_loss=summary.final_loss, iterations_run=summary.iterations_run,
        timings_json=json.dumps(summary.timings), notes=summary.notes, warnings=summary.warnings,
        metrics_json=json.dumps(summary.metrics) if summary.metrics is not None else "",
        self_calibration_json=json.dumps(list(summary.self_calibration)) if summary.self_calibration else "",
        blurred_f_numbers=summary.blurred_f_numbers, prior=summary.prior,
    )  # fmt: skip
    if summary.alpha_m is not None:
        message.alpha, message.beta = summary.alpha_m, summary.beta_m
    return message


def summary_from_proto(message: pb.ResultMetadata) -> ResultSummary:
    """The server's ResultMetadata; its JSON fields are the server's, so bad JSON is a :class:`WireError`."""
    try:
        metrics = json.loads(message.metrics_json) if message.metrics_json else None
        timings = json.loads(message.timings_json) if message.timings_json else {}
        calibration = json.loads(message.self_calibration_json) if message.self_calibration_json else []
    except ValueError as error:
        raise WireError(f"ResultMetadata: a JSON field is not JSON ({error})") from None
    if not all(math.isfinite(n) and n > 0 for n in message.blurred_f_numbers):
        given = list(message.blurred_f_numbers)
        raise WireError(f"ResultMetadata: blurred_f_numbers must be finite and > 0, got {given}")
    if not isinstance(calibration, list) or not all(isinstance(d, dict) and _calibration_doc(d) for d in calibration):
        raise WireError("ResultMetadata: self_calibration_json must be a list of frame calibrations")
    return ResultSummary(
        iterations_run=message.iterations_run, final_loss=message.final_loss,
        alpha_m=message.alpha if message.HasField("alpha") else None,
        beta_m=message.beta if message.HasField("beta") else None,
        notes=tuple(message.notes), timings=timings, metrics=metrics, warnings=tuple(message.warnings),
        self_calibration=tuple(calibration), blurred_f_numbers=tuple(message.blurred_f_numbers), prior=message.prior,
    )  # fmt: skip


def _calibration_doc(doc: dict[str, Any]) -> bool:
    """Whether ``doc`` has every field :func:`defocus_common.results.calibration_line` reads, each of its kind:
    numbers, three gains, two shifts, a registered flag (and a reason where it is False)."""

    def numbers(value: Any, count: int | None = None) -> bool:
        values = value if isinstance(value, list) else [value]
        return (count is None or len(values) == count) and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in values
        )

    return (
        all(numbers(doc.get(k)) for k in ("f_number", "corner_illumination", "rotation_deg", "scale"))
        and isinstance(doc.get("gain"), list) and numbers(doc["gain"], 3)
        and isinstance(doc.get("shift_px"), list) and numbers(doc["shift_px"], 2)
        and isinstance(doc.get("registered"), bool) and (doc["registered"] or isinstance(doc.get("reason"), str))
        and (doc.get("applied") is None or (isinstance(doc["applied"], dict)
                                            and all(isinstance(v, bool) for v in doc["applied"].values())))
    )  # fmt: skip
