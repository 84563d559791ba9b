"""Summary tables on disk: write, append and read ``/sensorvault/summary/<table>``.

Format 2 (written since this module): string columns dictionary-coded, a ``<table>_strings``
dataset beside each table (``layout``, ``recorder.summary_codec``). Format 1 (variable-length
string columns) is still read, and appended to in place. Call under ``recorder.h5lock.H5_LOCK``.
"""

from __future__ import annotations

import secrets

import h5py
import numpy as np

from recorder import layout as L
from recorder.summary_codec import Coded, decode, encode

TMP_PREFIX = ".sv_tmp_"  # as recorder.h5writer's staged names


def _create(parent: h5py.Group, name: str, data: np.ndarray) -> h5py.Dataset:
    if name in parent:
        del parent[name]
    return parent.create_dataset(name, data=data, maxshape=(None,),
                                 chunks=True if data.size else None)


def write_table(parent: h5py.Group, name: str, table: np.ndarray) -> None:
    """(Re)write summary table ``name`` from in-memory rows (format 2): the coded table and
    its string table go under temporary names first, then the links are swapped."""
    index: dict[str, int] = {}
    coded = encode(table, index)
    strings = np.array(list(index), dtype=L.STR_DTYPE)
    sname = L.summary_strings_name(name)
    tag = np.int64(secrets.randbits(63))
    for final, data in ((sname, strings), (name, coded)):
        ds = _create(parent, TMP_PREFIX + final, data)
        ds.attrs.create(L.ATTR_SUMMARY_STRINGS_ID, tag, dtype=np.int64)
    for final in (name, sname):
        if final in parent:
            del parent[final]
        parent.move(TMP_PREFIX + final, final)


def _strings(ds: h5py.Dataset) -> list[str]:
    return [str(s) for s in ds.asstr("utf-8", "replace")[()].tolist()] if ds.shape[0] else []


def _coded_pair(parent: h5py.Group, name: str) -> tuple[h5py.Dataset, h5py.Dataset] | None:
    """(table, string table) when ``name`` is a consistent format-2 table, else None."""
    sname = L.summary_strings_name(name)
    if sname not in parent or name not in parent:
        return None
    table, strings = parent[name], parent[sname]
    tag = table.attrs.get(L.ATTR_SUMMARY_STRINGS_ID)
    if tag is None or strings.attrs.get(L.ATTR_SUMMARY_STRINGS_ID) != tag:
        return None
    return table, strings


def _growable(ds: h5py.Dataset) -> bool:
    return ds.ndim == 1 and ds.chunks is not None and ds.maxshape[0] is None


def _grow(ds: h5py.Dataset, rows: np.ndarray) -> None:
    n = int(ds.shape[0])
    if rows.size:
        ds.resize((n + rows.size,))
        ds[n:] = rows


def append_rows(parent: h5py.Group, name: str, rows: np.ndarray) -> bool:
    """Append in-memory ``rows`` to table ``name`` in place (new strings appended to its
    string table); False, nothing done, when it cannot grow (fixed size, other dtype)."""
    pair = _coded_pair(parent, name)
    if pair is not None:
        table, strings = pair
        disk = L.summary_disk_dtype(rows.dtype)
        if not (_growable(table) and _growable(strings)) or table.dtype != disk:
            return False
        known = _strings(strings)
        index = {s: i for i, s in enumerate(known)}
        coded = encode(rows, index)
        _grow(strings, np.array(list(index)[len(known):], dtype=L.STR_DTYPE))
        _grow(table, coded)
        return True
    ds = parent[name]
    if L.summary_strings_name(name) in parent or not _growable(ds) or ds.dtype != rows.dtype:
        return False
    _grow(ds, rows)  # format 1: same vlen dtype
    return True


def read_table(parent: h5py.Group, name: str, dtype: np.dtype,
               with_strings: bool = True) -> tuple[np.ndarray, dict[str, Coded]] | None:
    """In-memory rows of table ``name`` and the codes of its string columns (empty for
    format 1); None when the table is missing, inconsistent or not in either format.
    ``with_strings=False``: a format-2 table keeps its codes (``summary_codec.decode``)."""
    if name not in parent:
        return None
    pair = _coded_pair(parent, name)
    if pair is not None:
        table, strings = pair
        try:
            return decode(np.asarray(table[()]), _strings(strings), dtype, with_strings)
        except ValueError:
            return None
    if L.summary_strings_name(name) in parent:
        return None  # a coded table without a matching string table: not trusted
    raw = np.asarray(parent[name][()])
    out = _normalize_v1(raw, dtype)
    return None if out is None else (out, {})


def _text(value: object) -> str:
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    return str(value)


def _normalize_v1(raw: np.ndarray, dtype: np.dtype) -> np.ndarray | None:
    """A format-1 table in exactly ``dtype`` with str (not bytes) in string fields; None if
    a field is missing or a string field is not stored as strings."""
    if raw.dtype.names is None or dtype.names is None:
        return None
    if any(n not in raw.dtype.names for n in dtype.names):
        return None
    out = np.empty(raw.shape[0] if raw.ndim else 0, dtype=dtype)
    strcols = set(L.summary_string_columns(dtype))
    for name in dtype.names:
        col = raw[name]
        if name in strcols:
            if col.dtype.kind != "O":
                return None
            seen: dict[object, str] = {}  # summary strings repeat a lot: decode each once
            out[name] = [
                seen[v] if v in seen else seen.setdefault(v, _text(v)) for v in col.tolist()
            ]
        else:
            out[name] = col
    return out
