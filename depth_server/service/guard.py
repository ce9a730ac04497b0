"""A server interceptor that turns requests protobuf cannot decode into INVALID_ARGUMENT.

gRPC answers a request its deserializer rejects (a string field that is not UTF-8, a truncated
message) with a bare UNKNOWN or INTERNAL. Here the deserializer never raises: it hands the servicer
an :class:`Undecodable` marker, and the call is aborted with a precise status instead.
"""

from __future__ import annotations

from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any

import grpc

_MESSAGE = "the request is not a valid {kind} message (a string field that is not UTF-8, or broken bytes)"


GUARDED_PREFIX = "/defocus.v1."


class Undecodable:
    def __init__(self, kind: str) -> None:
        self.kind = kind


def _tolerant(deserializer: Callable[[bytes], Any] | None) -> Callable[[bytes], Any] | None:
    if deserializer is None:
        return None
    kind = getattr(getattr(deserializer, "__self__", None), "__name__", "request")

    def decode(data: bytes) -> Any:
        try:
            return deserializer(data)
        except Exception:
            return Undecodable(kind)

    return decode


async def _refuse(context: grpc.aio.ServicerContext, marker: Undecodable) -> None:
    await context.abort(grpc.StatusCode.INVALID_ARGUMENT, _MESSAGE.format(kind=marker.kind))


async def _checked(iterator: AsyncIterator[Any], context: grpc.aio.ServicerContext) -> AsyncIterator[Any]:
    async for message in iterator:
        if isinstance(message, Undecodable):
            await _refuse(context, message)
        yield message


class DecodeGuard(grpc.aio.ServerInterceptor):
    async def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], Awaitable[grpc.RpcMethodHandler]],
        details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler:
        handler = await continuation(details)
        if handler is None or not details.method.startswith(GUARDED_PREFIX):
            return handler  # health checking and reflection: grpc's own servicers, left as they are
        decode = _tolerant(handler.request_deserializer)
        if handler.unary_unary:
            behaviour = handler.unary_unary

            async def unary_unary(request, context):
                if isinstance(request, Undecodable):
                    await _refuse(context, request)
                return await behaviour(request, context)

            return handler._replace(request_deserializer=decode, unary_unary=unary_unary)
        if handler.unary_stream:
            behaviour = handler.unary_stream

            async def unary_stream(request, context):
                if isinstance(request, Undecodable):
                    await _refuse(context, request)
                async for item in behaviour(request, context):
                    yield item

            return handler._replace(request_deserializer=decode, unary_stream=unary_stream)
        if handler.stream_unary:
            behaviour = handler.stream_unary

            async def stream_unary(request_iterator, context):
                return await behaviour(_checked(request_iterator, context), context)

            return handler._replace(request_deserializer=decode, stream_unary=stream_unary)
        behaviour = handler.stream_stream

        async def stream_stream(request_iterator, context):
            async for item in behaviour(_checked(request_iterator, context), context):
                yield item

        return handler._replace(request_deserializer=decode, stream_stream=stream_stream)
