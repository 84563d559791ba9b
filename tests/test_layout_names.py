"""Summary-table column names are spelled only in recorder/layout.py (COL_* constants)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from recorder import layout as L

ROOT = Path(__file__).resolve().parents[1]
# Column names that are nothing but layout (config keys and JSON fields share the others).
LAYOUT_ONLY = (
    "stamp_seconds", "stamp_nanos", "intrinsics_uuid", "intrinsic_matrix", "boundingbox",
    "num_points", "data_uuid", "data_kind", "header_seq",
)


def test_summary_columns_are_the_col_constants() -> None:
    assert L.SUMMARY_IMAGE_DTYPE.names == (
        L.COL_UUID, L.COL_STAMP_SECONDS, L.COL_STAMP_NANOS, L.COL_FRAME_ID,
        L.COL_INTRINSICS_UUID, L.COL_HEIGHT, L.COL_WIDTH, L.COL_ENCODING,
    )
    assert L.SUMMARY_LABEL_DTYPE.names == (
        L.COL_DATA_UUID, L.COL_DATA_KIND, L.COL_CATEGORY, L.COL_LABEL, L.COL_INSTANCE_UUID,
        L.COL_CONFIDENCE,
    )
    assert set(L.PACKED_STRING_FIELDS) <= set(L.PACKED_IMAGE_DTYPE.names or ())


def test_summary_stamps_ns_is_exact_and_vectorized() -> None:
    table = np.zeros(3, dtype=L.SUMMARY_POINTCLOUD_DTYPE)
    table[L.COL_STAMP_SECONDS] = [0, 1_700_000_000, 9_223_372_036]
    table[L.COL_STAMP_NANOS] = [5, 999_999_999, 854_775_807]
    got = L.summary_stamps_ns(table)
    assert got.dtype == np.int64
    assert got.tolist() == [5, 1_700_000_000_999_999_999, 2**63 - 1]  # no int32 overflow
    assert got.tolist() == [
        L.stamp_to_ns(int(s), int(n))
        for s, n in zip(table[L.COL_STAMP_SECONDS], table[L.COL_STAMP_NANOS], strict=True)
    ]


def test_no_module_but_layout_spells_summary_column_names() -> None:
    pattern = re.compile("[\"'](" + "|".join(LAYOUT_ONLY) + ")[\"']")
    offenders = []
    for package in ("recorder", "server"):
        for path in sorted((ROOT / package).rglob("*.py")):
            rel = path.relative_to(ROOT).as_posix()
            if rel == "recorder/layout.py" or rel.startswith("server/api/"):
                continue
            for no, line in enumerate(path.read_text().splitlines(), 1):
                if pattern.search(line):
                    offenders.append(f"{rel}:{no}: {line.strip()}")
    assert offenders == []

