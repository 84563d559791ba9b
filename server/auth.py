"""Access: bearer-token control for the RPCs that write (handoff, labels), and TLS files.

When the server has a token (``--token`` or ``SENSORVAULT_TOKEN``), every call to a writing
service must carry ``authorization: Bearer <token>`` metadata, else it ends with
UNAUTHENTICATED before its handler runs. Reading RPCs (queries, meta, health, reflection)
stay open. Tokens are compared with :func:`hmac.compare_digest`.

TLS: :func:`server_credentials` (``serve --tls-cert/--tls-key``) and
:func:`channel_credentials` (clients' ``--tls-ca``) read PEM files into gRPC credentials.
"""

from __future__ import annotations

import hmac
import os
from collections.abc import Awaitable, Callable, Iterable
from pathlib import Path
from typing import Any

import grpc

from recorder.errors import UsageError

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


def _read_pem(path: str | os.PathLike[str], what: str) -> bytes:
    try:
        data = Path(path).read_bytes()
    except OSError as err:
        raise UsageError(f"cannot read the {what} {path}: {err.strerror or err}") from err
    if b"-----BEGIN" not in data:
        raise UsageError(f"the {what} {path} is not a PEM file")
    return data


def server_credentials(
    cert: str | os.PathLike[str], key: str | os.PathLike[str]
) -> grpc.ServerCredentials:
    """TLS credentials of a server from its PEM certificate (chain) and private key."""
    return grpc.ssl_server_credentials(
        [(_read_pem(key, "TLS key"), _read_pem(cert, "TLS certificate"))]
    )


def channel_credentials(ca: str | os.PathLike[str]) -> grpc.ChannelCredentials:
    """TLS credentials of a client that trusts the PEM CA certificate(s) in ``ca``."""
    return grpc.ssl_channel_credentials(root_certificates=_read_pem(ca, "TLS CA certificate"))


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
    """A handler of the same shape as ``handler`` that ends every call with
    :class:`server.errors.Unauthenticated`, coded by the one error table of grpc_api."""
    from server.errors import Unauthenticated
    from server.grpc_api import status_for

    err = Unauthenticated(message)
    code = status_for(err)
    assert code is not None, "server.grpc_api.STATUS_BY_ERROR must map Unauthenticated"

    async def deny_unary(_request: object, context: grpc.aio.ServicerContext) -> None:
        await context.abort(code, str(err))

    async def deny_stream(_requests: object, context: grpc.aio.ServicerContext) -> None:
        await context.abort(code, str(err))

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
