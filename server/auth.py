"""Bearer-token access control for the RPCs that write (handoff, labels).

When the server has a token (``--token`` or ``SENSORVAULT_TOKEN``), every call to a writing
service must carry ``authorization: Bearer <token>`` metadata, else it ends with
UNAUTHENTICATED before its handler runs. Reading RPCs (queries, meta, health, reflection)
stay open. Tokens are compared with :func:`hmac.compare_digest`.
"""

from __future__ import annotations

import hmac
import os
from collections.abc import Awaitable, Callable, Iterable
from typing import Any

import grpc

TOKEN_ENV = "SENSORVAULT_TOKEN"
METADATA_KEY = "authorization"
SCHEME = "Bearer"

# Services whose every method writes to the data folder.
WRITING_SERVICES: frozenset[str] = frozenset(
    {"sensorvault.v1.HandoffService", "sensorvault.v1.LabelService"}
)


def token_from(flag: str | None) -> str | None:
    """The server's token: the flag, else the environment variable; None (open) when neither."""
    token = flag if flag is not None else os.environ.get(TOKEN_ENV)
    return token or None


def bearer_metadata(token: str | None) -> tuple[tuple[str, str], ...]:
    """Call metadata a client sends for ``token`` (nothing for None)."""
    return ((METADATA_KEY, f"{SCHEME} {token}"),) if token else ()


def is_writing_method(method: str) -> bool:
    """``/sensorvault.v1.LabelService/AddLabels`` -> True."""
    service = method.lstrip("/").split("/", 1)[0]
    return service in WRITING_SERVICES


def token_matches(metadata: Iterable[tuple[str, Any]] | None, expected: str) -> bool:
    """True when ``metadata`` carries ``authorization: Bearer <expected>``."""
    want = f"{SCHEME} {expected}".encode()
    for key, value in metadata or ():
        if key.lower() != METADATA_KEY:
            continue
        got = value if isinstance(value, bytes) else str(value).encode()
        if hmac.compare_digest(got, want):
            return True
    return False


def _denying_handler(handler: grpc.RpcMethodHandler, message: str) -> grpc.RpcMethodHandler:
    """A handler of the same shape as ``handler`` that ends every call with UNAUTHENTICATED."""

    async def deny_unary(_request: object, context: grpc.aio.ServicerContext) -> None:
        await context.abort(grpc.StatusCode.UNAUTHENTICATED, message)

    async def deny_stream(_requests: object, context: grpc.aio.ServicerContext) -> None:
        await context.abort(grpc.StatusCode.UNAUTHENTICATED, message)

    des, ser = handler.request_deserializer, handler.response_serializer
    if handler.unary_unary is not None:
        return grpc.unary_unary_rpc_method_handler(deny_unary, des, ser)
    if handler.unary_stream is not None:
        return grpc.unary_stream_rpc_method_handler(deny_unary, des, ser)
    if handler.stream_unary is not None:
        return grpc.stream_unary_rpc_method_handler(deny_stream, des, ser)
    return grpc.stream_stream_rpc_method_handler(deny_stream, des, ser)


class TokenInterceptor(grpc.aio.ServerInterceptor):
    """Requires the bearer token on writing services; a no-op when ``token`` is None."""

    def __init__(self, token: str | None) -> None:
        self._token = token or None

    async def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], Awaitable[grpc.RpcMethodHandler]],
        handler_call_details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler:
        handler = await continuation(handler_call_details)
        method = handler_call_details.method
        if self._token is None or handler is None or not is_writing_method(method):
            return handler
        if token_matches(handler_call_details.invocation_metadata, self._token):
            return handler
        return _denying_handler(
            handler, f"{method} writes data: it needs 'authorization: Bearer <token>' metadata"
        )
