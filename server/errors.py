"""The server's error hierarchy.

Every error a client can cause is a :class:`ServerError`. The gRPC layer maps these classes,
looked up along the MRO, to status codes in ONE table (``server.grpc_api``); the CLI prints
the message as one line. Domain modules (query, tf, geometry, index) raise only these.
"""

from __future__ import annotations

from recorder.errors import SensorvaultError


class ServerError(SensorvaultError):
    """Base of every error of the server package."""


class InvalidArgument(ServerError):
    """A request is malformed: bad polygon, ``to`` before ``from``, unknown data type, ..."""

    exit_code = 2


class NotFound(ServerError):
    """An unknown project, data uuid or frame."""


class MissingTransform(NotFound):
    """No transform between two frames at a stamp: no path, or outside the recorded range.

    The server never extrapolates; data whose tf cannot be resolved is listed as "missing tf".
    """


class AlreadyExists(ServerError):
    """The object to create exists already (e.g. a project file handed over twice)."""


class Unauthenticated(ServerError):
    """The caller did not prove who it is."""


class PermissionDenied(ServerError):
    """The caller may not do this (e.g. a path outside the data folder)."""


class LoadFailed(ServerError):
    """A project file could not be loaded (corrupt, truncated, not a SEEREP project)."""


class ResourceExhausted(ServerError):
    """A request exceeds a server limit (too many polygon vertices, too many results, ...)."""


class FailedPrecondition(ServerError):
    """The system is not in a state where the request can run (e.g. project being replaced)."""
