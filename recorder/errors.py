"""The recorder's error hierarchy.

Every error a user can cause is a :class:`SensorvaultError`; the CLI prints its message as
one line on stderr and exits with its ``exit_code``. Lower-level errors (h5py, rosbags, zenoh)
are wrapped with ``raise ... from err``.
"""

from __future__ import annotations


class SensorvaultError(Exception):
    """Base of every user-facing error of sensorvault (the server's errors derive from it)."""

    exit_code = 1


class UsageError(SensorvaultError):
    """A bad flag value or a bad combination of flags."""

    exit_code = 2


class ConfigError(UsageError):
    """The TOML config file is missing, unreadable or holds a bad value."""


class RecorderError(SensorvaultError):
    """Base of the recorder's own errors."""


class LayoutError(RecorderError):
    """A file is not a readable project in the SEEREP layout."""


class SourceError(RecorderError):
    """A source (bag file, Zenoh session, synthetic robot) cannot deliver messages."""


class DecodeError(RecorderError):
    """A message payload cannot be decoded or converted (counted as bad, never fatal)."""


class WriterError(RecorderError):
    """The HDF5 writer failed; the file was closed with what was flushed intact."""


class DiskFullError(WriterError):
    """No space left on the device (or the file size limit was hit)."""


class RecoverError(RecorderError):
    """A crashed file could not be made readable."""
