"""Requests that do not parse end with INVALID_ARGUMENT, not gRPC's generic UNKNOWN.

grpc-python reports a request whose bytes are not a valid protobuf message as ``UNKNOWN``
("Unexpected DecodeError"). :class:`DecodeGuard` wraps the request deserializer of every
sensorvault method: bytes that do not parse become an :class:`Undecodable` marker, and the
call ends with INVALID_ARGUMENT naming the expected message type before the servicer runs.
Other services (health, reflection) are left as they are.
"""

from __future__ import annotations

import inspect
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any

import grpc

PREFIX = "/sensorvault.v1."


class Undecodable:
    """Stands in for a request message whose bytes did not parse."""

    def __init__(self, method: str, error: Exception) -> None:
        self.message = f"{method}: the request is not a valid protobuf message ({error})"


def _guarded(des: Callable[[bytes], Any], method: str) -> Callable[[bytes], Any]:
    def parse(data: bytes) -> Any:
        try:
            return des(data)
        except Exception as err:  # DecodeError and friends: reported as the call's status
            return Undecodable(method, err)

    return parse


async def _refuse(context: grpc.aio.ServicerContext, bad: Undecodable) -> None:
    await context.abort(grpc.StatusCode.INVALID_ARGUMENT, bad.message)


def _wrap(handler: grpc.RpcMethodHandler, method: str) -> grpc.RpcMethodHandler:
    des = _guarded(handler.request_deserializer, method)
    ser = handler.response_serializer
    if handler.unary_unary is not None:
        uu = handler.unary_unary

        async def unary_unary(request: Any, context: grpc.aio.ServicerContext) -> Any:
            if isinstance(request, Undecodable):
                await _refuse(context, request)
            return await uu(request, context)

        return grpc.unary_unary_rpc_method_handler(unary_unary, des, ser)
    if handler.unary_stream is not None and inspect.isasyncgenfunction(handler.unary_stream):
        us = handler.unary_stream

        async def unary_stream(request: Any, context: grpc.aio.ServicerContext) -> Any:
            if isinstance(request, Undecodable):
                await _refuse(context, request)
            async for item in us(request, context):
                yield item

        return grpc.unary_stream_rpc_method_handler(unary_stream, des, ser)
    if handler.stream_unary is not None:
        su = handler.stream_unary

        async def stream_unary(requests: AsyncIterator[Any], context: Any) -> Any:
            async def checked() -> AsyncIterator[Any]:
                async for request in requests:
                    if isinstance(request, Undecodable):
                        await _refuse(context, request)
                    yield request

            return await su(checked(), context)

        return grpc.stream_unary_rpc_method_handler(stream_unary, des, ser)
    return handler


class DecodeGuard(grpc.aio.ServerInterceptor):
    """See the module docstring; install it first among the server's interceptors."""

    async def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], Awaitable[grpc.RpcMethodHandler]],
        handler_call_details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler:
        handler = await continuation(handler_call_details)
        method = handler_call_details.method
        if handler is None or handler.request_deserializer is None or not method.startswith(
            PREFIX
        ):
            return handler
        return _wrap(handler, method)
