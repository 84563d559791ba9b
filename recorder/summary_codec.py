"""Dictionary coding of the summary tables' string columns (summary format 2, ``layout``).

In memory a summary table (``layout.SUMMARY_*_DTYPE``) holds Python strings; on disk
(``layout.summary_disk_dtype``) each string column holds ``uint32`` codes into one string
table per summary table. :func:`encode` turns memory rows into disk rows (growing the string
table), :func:`decode` the reverse, vectorised, and also returns each column's codes so the
server's index need not factorize the strings again (:class:`Coded`).

Pure: numpy only, no file I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from recorder import layout as L


def row_dtype(n: int) -> type[np.signedinteger]:
    """The integer type that holds every number below ``n`` exactly (row numbers, codes):
    int32 below 2**31 - 1 (half the memory of int64), else int64."""
    return np.int32 if n < np.iinfo(np.int32).max else np.int64


@dataclass(frozen=True, slots=True)
class Coded:
    """One string column as codes: ``strings[codes[i]]`` is row i's value."""

    codes: np.ndarray  # int[N] (the disk's uint32 codes as they are, or int64)
    strings: list[str]

    def factorized(self) -> tuple[np.ndarray, list[str]]:
        """(codes, names): ``names`` the sorted distinct values used, codes into it (int32,
        or int64 for more than 2**31 - 1 strings)."""
        n = len(self.strings)
        if self.codes.size == 0:
            return self.codes.astype(np.int64), []
        seen = np.zeros(n, dtype=bool)  # a scatter: no int64 copy of the codes (bincount)
        seen[self.codes] = True
        used = np.flatnonzero(seen)
        names_used = [self.strings[i] for i in used.tolist()]
        # Python's sort of str is code-point order, as np.unique's; several times faster
        # for the ~1e5 instance uuids of a large project (no fixed-width copies)
        order = sorted(range(len(names_used)), key=names_used.__getitem__)
        ordered = [names_used[i] for i in order]
        first = [True, *(a != b for a, b in zip(ordered[1:], ordered[:-1], strict=True))]
        kind = row_dtype(n)  # int32 codes when they fit (half the memory of 1e6 labels)
        inv = np.empty(len(order), dtype=kind)  # equal strings (a foreign table) merge
        inv[np.asarray(order, dtype=np.int64)] = np.cumsum(first) - 1
        remap = np.zeros(n, dtype=kind)
        remap[used] = inv
        return remap[self.codes], [v for v, f in zip(ordered, first, strict=True) if f]


def _text(value: object) -> str:
    if isinstance(value, str):
        return value
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    return str(value)


def encode(table: np.ndarray, index: dict[str, int]) -> np.ndarray:
    """``table`` (an in-memory summary dtype) as disk rows; ``index`` maps string -> code
    and gets the new strings appended (in code order: ``list(index)`` is the string table)."""
    dtype = table.dtype
    out = np.empty(table.shape[0], dtype=L.summary_disk_dtype(dtype))
    strcols = set(L.summary_string_columns(dtype))
    for name in dtype.names or ():
        if name not in strcols:
            out[name] = table[name]
            continue
        local: dict[object, int] = {}  # raw value -> code; a dict pass beats sorting strings

        def code(v: object, local: dict[object, int] = local) -> int:
            c = local.get(v)
            if c is None:
                c = local[v] = index.setdefault(_text(v), len(index))
            return c

        out[name] = np.fromiter((code(v) for v in table[name].tolist()),
                                dtype=L.DTYPE_SUMMARY_CODE, count=table.shape[0])
    return out


def decode(raw: np.ndarray, strings: list[str], dtype: np.dtype,
           with_strings: bool = True) -> tuple[np.ndarray, dict[str, Coded]]:
    """Disk rows ``raw`` as an in-memory table of ``dtype`` and the codes of its string
    columns; ValueError when a column is missing or a code is out of range.

    ``with_strings=False``: the table keeps the disk dtype (codes in the string columns);
    the returned codes are then the only way to their values (saves building Python string
    columns when the caller, like the server's index, only needs the codes); the table
    returned is then ``raw`` itself when ``raw`` already has the disk dtype."""
    names = raw.dtype.names or ()
    for name in dtype.names or ():
        if name not in names:
            raise ValueError(f"summary table lacks column {name}")
    n = raw.shape[0] if raw.ndim else 0
    out_dtype = dtype if with_strings else L.summary_disk_dtype(dtype)
    # the disk rows as they are when they already have the wanted layout (no copy)
    same = raw.ndim == 1 and raw.dtype == out_dtype
    out = raw if same else np.empty(n, dtype=out_dtype)
    table = np.asarray(strings, dtype=object) if strings else np.zeros(0, dtype=object)
    coded: dict[str, Coded] = {}
    strcols = set(L.summary_string_columns(dtype))
    for name in dtype.names or ():
        col = raw[name]
        if name not in strcols:
            if not same:
                out[name] = col
            continue
        if col.dtype.kind not in "ui":
            raise ValueError(f"summary column {name} is not coded")
        codes = col if col.dtype.kind == "u" else col.astype(np.int64)  # no copy of uint32
        if codes.size and (int(codes.min()) < 0 or int(codes.max()) >= len(strings)):
            raise ValueError(f"summary column {name} refers past its {len(strings)} strings")
        if with_strings:
            out[name] = table[codes]
        elif not same:
            out[name] = col
        coded[name] = Coded(codes, strings)
    return out, coded
