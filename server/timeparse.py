"""Parse user-given times: integer nanoseconds since the epoch, or ISO-8601.

Pure functions, no I/O. Accepted forms:

- ``1700000000123456789`` -- integer nanoseconds since the Unix epoch (int64 range, >= 0);
- ``2023-11-14T22:13:20Z``, ``2023-11-14T22:13:20.123456789+01:00``, ``2023-11-14 22:13``,
  ``2023-11-14`` -- ISO-8601 date, optional time (a ``T`` or a space between), optional
  fraction of 1 to 9 digits (kept to the nanosecond), optional offset ``Z``/``+HH:MM``/
  ``+HHMM``/``+HH``. A time without an offset is UTC.

Anything else raises :class:`TimeParseError` (a ``ValueError``) naming the bad text.
"""

from __future__ import annotations

import re
from datetime import UTC, datetime, timedelta, timezone

INT64_MAX = 2**63 - 1

_ISO = re.compile(
    r"""^(?P<y>\d{4})-(?P<mo>\d{2})-(?P<d>\d{2})
        (?:[T\ ](?P<h>\d{2}):(?P<mi>\d{2})
            (?::(?P<s>\d{2})(?:[.,](?P<frac>\d{1,9}))?)?
            (?P<tz>Z|z|[+-]\d{2}(?::?\d{2})?)?
        )?$""",
    re.VERBOSE,
)
_EPOCH = datetime(1970, 1, 1, tzinfo=UTC)


class TimeParseError(ValueError):
    """The text is neither integer nanoseconds nor an ISO-8601 time."""


def parse_time_ns(text: str) -> int:
    """Nanoseconds since the epoch for ``text`` (see the module docstring)."""
    value = text.strip()
    if re.fullmatch(r"[+-]?\d+", value):
        ns = int(value)
        if ns < 0 or ns > INT64_MAX:
            raise TimeParseError(f"time {text!r} is outside 0..{INT64_MAX} nanoseconds")
        return ns
    match = _ISO.match(value)
    if match is None:
        raise TimeParseError(
            f"time {text!r} is neither integer nanoseconds nor ISO-8601 "
            "(e.g. 2023-11-14T22:13:20.5Z)"
        )
    g = match.groupdict()
    try:
        tz = _parse_offset(g["tz"])
        moment = datetime(
            int(g["y"]),
            int(g["mo"]),
            int(g["d"]),
            int(g["h"] or 0),
            int(g["mi"] or 0),
            int(g["s"] or 0),
            tzinfo=tz,
        )
    except ValueError as err:
        raise TimeParseError(f"time {text!r}: {err}") from err
    frac = g["frac"] or ""
    nanos = int(frac.ljust(9, "0")) if frac else 0
    delta = moment - _EPOCH
    ns = (delta.days * 86_400 + delta.seconds) * 1_000_000_000 + nanos
    if ns < 0 or ns > INT64_MAX:
        raise TimeParseError(f"time {text!r} is before 1970 or beyond the int64 nanosecond range")
    return ns


def _parse_offset(tz: str | None) -> timezone:
    if tz is None or tz in ("Z", "z"):
        return UTC
    sign = -1 if tz[0] == "-" else 1
    digits = tz[1:].replace(":", "")
    hours = int(digits[:2])
    minutes = int(digits[2:4] or 0)
    if hours > 23 or minutes > 59:
        raise ValueError(f"bad UTC offset {tz!r}")
    return timezone(sign * timedelta(hours=hours, minutes=minutes))


def format_time_ns(ns: int) -> str:
    """ISO-8601 UTC with nanoseconds, e.g. ``2023-11-14T22:13:20.123456789Z``."""
    seconds, nanos = divmod(int(ns), 1_000_000_000)
    moment = _EPOCH + timedelta(seconds=seconds)
    return f"{moment.strftime('%Y-%m-%dT%H:%M:%S')}.{nanos:09d}Z"
