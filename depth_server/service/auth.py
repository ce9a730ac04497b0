"""Per-rig bearer tokens: a token file, and a server interceptor that refuses calls without one."""

from __future__ import annotations

import hmac
from collections.abc import Awaitable, Callable
from pathlib import Path

import grpc

from defocus_common.errors import InputError
from defocus_common.files import refuse_open_to_others
from defocus_common.ids import TOKEN_MIN_CHARS, IdError, RigName

ANONYMOUS_RIG = "default"
OPEN_PREFIXES = ("/grpc.health.v1.Health/", "/grpc.reflection.")


def load_tokens(path: Path) -> dict[str, str]:
    """Read ``RIG TOKEN`` lines (``#`` comments, blank lines allowed); return token → rig."""
    refuse_open_to_others(Path(path), "the token file (--token-file)")
    tokens: dict[str, str] = {}
    for number, line in enumerate(Path(path).read_text(encoding="utf-8").splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 2 or len(parts[1]) < TOKEN_MIN_CHARS:
            raise InputError(f"{path}:{number}: expected 'RIG TOKEN' (a token of ≥ {TOKEN_MIN_CHARS} characters)")
        try:
            RigName(parts[0], "the rig")
        except IdError as error:
            raise InputError(f"{path}:{number}: {error}") from None
        if parts[1] in tokens:
            raise InputError(f"{path}:{number}: this token is already given to rig {tokens[parts[1]]!r}")
        tokens[parts[1]] = parts[0]
    if not tokens:
        raise InputError(f"{path}: no token in the file")
    return tokens


class Authenticator:
    """Maps call metadata to a rig. Without tokens every caller is the one anonymous rig."""

    def __init__(self, tokens: dict[str, str] | None = None) -> None:
        self.tokens = tokens

    def rig(self, metadata) -> str | None:
        """The rig whose token the call presents; None for none, a wrong one, or more than one
        ``authorization`` header (ambiguous credentials: no header wins over another)."""
        if self.tokens is None:
            return ANONYMOUS_RIG
        headers = authorization_headers(metadata)
        if len(headers) != 1:
            return None
        header = headers[0]
        if not header.startswith("Bearer "):
            return None
        offered = header[len("Bearer ") :].strip()
        for token, rig in self.tokens.items():
            if hmac.compare_digest(token.encode(), offered.encode()):
                return rig
        return None


def authorization_headers(metadata) -> list[str]:
    """Every ``authorization`` value of the call's metadata (gRPC gives keys in lower case)."""
    return [value for key, value in metadata or () if key == "authorization"]


class AuthInterceptor(grpc.aio.ServerInterceptor):
    """UNAUTHENTICATED for every call without a valid token, except health checking and reflection."""

    def __init__(self, authenticator: Authenticator) -> None:
        self.authenticator = authenticator

    async def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], Awaitable[grpc.RpcMethodHandler]],
        details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler:
        handler = await continuation(details)
        if handler is None or details.method.startswith(OPEN_PREFIXES):
            return handler
        if self.authenticator.rig(details.invocation_metadata) is not None:
            return handler

        count = len(authorization_headers(details.invocation_metadata))
        reason = (
            f"{count} authorization headers: send exactly one (ambiguous credentials are refused)"
            if count > 1
            else "a valid bearer token is required (authorization: Bearer …)"
        )

        async def refuse(request_or_iterator, context):
            await context.abort(grpc.StatusCode.UNAUTHENTICATED, reason)

        if handler.unary_unary:
            return grpc.unary_unary_rpc_method_handler(
                refuse, handler.request_deserializer, handler.response_serializer
            )
        if handler.unary_stream:
            return grpc.unary_stream_rpc_method_handler(
                refuse, handler.request_deserializer, handler.response_serializer
            )
        if handler.stream_unary:
            return grpc.stream_unary_rpc_method_handler(
                refuse, handler.request_deserializer, handler.response_serializer
            )
        return grpc.stream_stream_rpc_method_handler(refuse, handler.request_deserializer, handler.response_serializer)
