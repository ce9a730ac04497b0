"""The manifest's domain form: the same bytes and digest as the wire message, so scenes stored by earlier
servers still read and clients' digests still match; arrays decode back to the frames they came from."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from capture_agent.raw import decode_raw, read_header
from defocus.v1 import depth_service_pb2 as pb
from defocus_common.wire import (
    CHUNK_BYTES,
    ArrayDecoder,
    ArraySpec,
    Manifest,
    WireError,
    check_array_manifest,
    encode_array,
)
from tests.support.raw_files import canon_bytes


@pytest.fixture(scope="module")
def canon_frame() -> np.ndarray:
    data = canon_bytes()
    return decode_raw(data, read_header(data, "canon.dng").white_balance).rgb


def test_manifest_round_trips_through_the_wire_message(canon_frame):
    encoded = encode_array("aif.npy", canon_frame)
    manifest = Manifest(json.dumps({"id": "canon"}), (encoded.manifest,))
    by_hand = pb.SceneManifest(
        scene_json=manifest.scene_json,
        arrays=[
            pb.ArrayManifest(
                name="aif.npy",
                dtype="<f4",
                shape=list(canon_frame.shape),
                byte_length=canon_frame.nbytes,
                sha256=hashlib.sha256(canon_frame.tobytes()).hexdigest(),
                codec=pb.CODEC_ZSTD,
                encoded_length=len(encoded.data),
            )
        ],
    )
    stored = by_hand.SerializeToString(deterministic=True)
    assert manifest.to_bytes() == stored
    assert manifest.digest() == hashlib.sha256(stored).hexdigest()
    assert Manifest.from_bytes(stored) == manifest
    assert Manifest.from_proto(manifest.to_proto()) == manifest
    assert manifest.disk_bytes() == canon_frame.nbytes + len(encoded.data)


def test_array_decodes_to_the_frame_in_any_chunking(canon_frame):
    encoded = encode_array("aif.npy", canon_frame)
    for size in (977, len(encoded.data) // 7 + 1, CHUNK_BYTES):
        out = bytearray()
        decoder = ArrayDecoder(encoded.manifest, out.extend)
        for i in range(0, len(encoded.data), size):
            decoder.feed(encoded.data[i : i + size])
        decoder.close()
        np.testing.assert_array_equal(np.frombuffer(bytes(out), "<f4").reshape(canon_frame.shape), canon_frame)


@pytest.mark.parametrize("data", [b"\xff\xff\xff", b"\x0a\x05abc", b"\x12\x03\x08"])
def test_bytes_that_are_no_manifest_are_refused(data):
    with pytest.raises(WireError, match="manifest: not a SceneManifest"):
        Manifest.from_bytes(data)


def test_unknown_codec_is_named_and_refused(canon_frame):
    message = encode_array("aif.npy", canon_frame).manifest.to_proto()
    message.codec = 7
    spec = ArraySpec.from_proto(message)
    assert spec.codec == "unknown (7)"
    with pytest.raises(WireError, match=r"array aif.npy: codec must be one of \('none', 'zstd'\), got unknown \(7\)"):
        check_array_manifest(spec)
    message.codec = pb.CODEC_UNSPECIFIED
    with pytest.raises(WireError, match="codec must be one of"):
        check_array_manifest(ArraySpec.from_proto(message))


def test_codec_none_needs_equal_lengths(canon_frame):
    spec = encode_array("aif.npy", canon_frame).manifest
    raw = ArraySpec(**{**spec.__dict__, "codec": "none", "encoded_length": spec.byte_length})
    check_array_manifest(raw)
    with pytest.raises(WireError, match="with codec none encoded_length must equal byte_length"):
        check_array_manifest(ArraySpec(**{**raw.__dict__, "encoded_length": spec.byte_length - 4}))
