"""server.timeparse: integer nanoseconds and ISO-8601, to the nanosecond."""

from __future__ import annotations

from datetime import UTC, datetime

import pytest
from hypothesis import given
from hypothesis import strategies as st

from server.timeparse import TimeParseError, format_time_ns, parse_time_ns

# 2023-11-14T22:13:20Z, computed independently of the module under test.
BASE_NS = int(datetime(2023, 11, 14, 22, 13, 20, tzinfo=UTC).timestamp()) * 1_000_000_000


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("0", 0),
        ("1700000000123456789", 1_700_000_000_123_456_789),
        (" 42 ", 42),
        ("2023-11-14T22:13:20Z", BASE_NS),
        ("2023-11-14T22:13:20", BASE_NS),
        ("2023-11-14 22:13:20", BASE_NS),
        ("2023-11-14T22:13:20.5Z", BASE_NS + 500_000_000),
        ("2023-11-14T22:13:20.123456789Z", BASE_NS + 123_456_789),
        ("2023-11-14T22:13:20,000000001Z", BASE_NS + 1),
        ("2023-11-14T23:13:20+01:00", BASE_NS),
        ("2023-11-14T23:13:20+0100", BASE_NS),
        ("2023-11-14T21:43:20-00:30", BASE_NS),
        ("2023-11-14T23:13:20+01", BASE_NS),
        ("2023-11-14T22:13Z", BASE_NS - 20 * 1_000_000_000),
        ("2023-11-14", BASE_NS - (22 * 3600 + 13 * 60 + 20) * 1_000_000_000),
        ("1970-01-01T00:00:00Z", 0),
    ],
)
def test_parses(text: str, expected: int) -> None:
    assert parse_time_ns(text) == expected


@pytest.mark.parametrize(
    "text",
    [
        "",
        "yesterday",
        "-1",
        "9223372036854775808",
        "2023-13-01",
        "2023-02-30T00:00:00Z",
        "2023-11-14T25:00:00Z",
        "2023-11-14T22:13:20.1234567890Z",
        "2023-11-14T22:13:20+25:00",
        "1969-12-31T23:59:59Z",
        "1.5",
    ],
)
def test_rejects(text: str) -> None:
    with pytest.raises(TimeParseError, match="time"):
        parse_time_ns(text)


def test_format() -> None:
    assert format_time_ns(BASE_NS + 7) == "2023-11-14T22:13:20.000000007Z"


@given(st.integers(min_value=0, max_value=2**63 - 1))
def test_format_parse_round_trip(ns: int) -> None:
    assert parse_time_ns(format_time_ns(ns)) == ns
