"""Direct libhdf5 calls (ctypes) for the writer's per-message hot path.

A message in SEEREP's layout is a group, ~10 scalar attributes and a raw dataset. Through
h5py's low-level API each attribute costs an ``AttrID`` (weakref-registered, closed at
garbage collection), a dataspace object and, for strings, a numpy object array converted in
Python. This module calls the same libhdf5 functions of the library h5py itself loaded
(found in ``/proc/self/maps``, its version checked against h5py's), with plain integer
handles and reusable ctypes buffers, so the files are identical and the Python part of an
attribute is a few calls (groups copied from a template, :class:`GroupTemplates`, have the
same content; only their object headers are laid out in one piece). :data:`LIB` is None
when the library cannot be found that way; the writer then uses h5py.

Every function raises :class:`H5CallError` (a RuntimeError) when libhdf5 reports a failure
and closes what it opened. Call under :data:`recorder.h5lock.H5_LOCK`.
"""

from __future__ import annotations

import ctypes
import itertools
import os
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass
from typing import Any, Final

import h5py
from h5py import h5f, h5g, h5p, h5t

from recorder import layout as L

_HID = ctypes.c_int64
_HERR = ctypes.c_int
_P_DEFAULT: Final = 0  # H5P_DEFAULT
_S_SCALAR: Final = 0  # H5S_SCALAR (H5S_class_t)
_HADDR_UNDEF: Final = (1 << 64) - 1


class H5CallError(RuntimeError):
    """A libhdf5 function called through ctypes reported a failure."""


def _find_library() -> Any:
    """The libhdf5 that h5py loaded, or None (not found, or a different version)."""
    try:
        with open("/proc/self/maps", encoding="utf-8", errors="replace") as fh:
            paths = {line.split()[-1] for line in fh if "libhdf5" in line and "/" in line}
    except OSError:
        return None
    for path in sorted(paths):
        base = os.path.basename(path)
        if not base.startswith("libhdf5") or base.startswith("libhdf5_") or ".so" not in base:
            continue
        try:
            lib = ctypes.CDLL(path)
            major, minor, release = ctypes.c_uint(), ctypes.c_uint(), ctypes.c_uint()
            if lib.H5get_libversion(
                ctypes.byref(major), ctypes.byref(minor), ctypes.byref(release)
            ) < 0:
                continue
        except (OSError, AttributeError):
            continue
        if (major.value, minor.value, release.value) != h5py.version.hdf5_version_tuple[:3]:
            continue
        return lib
    return None


def _declare(lib: Any) -> None:
    for name, res, args in (
        ("H5Gcreate2", _HID, [_HID, ctypes.c_char_p, _HID, _HID, _HID]),
        ("H5Gclose", _HERR, [_HID]),
        ("H5Acreate2", _HID, [_HID, ctypes.c_char_p, _HID, _HID, _HID, _HID]),
        ("H5Awrite", _HERR, [_HID, _HID, ctypes.c_void_p]),
        ("H5Aclose", _HERR, [_HID]),
        ("H5Screate", _HID, [ctypes.c_int]),
        ("H5Screate_simple", _HID, [ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p]),
        ("H5Sclose", _HERR, [_HID]),
        ("H5Dcreate2", _HID, [_HID, ctypes.c_char_p, _HID, _HID, _HID, _HID, _HID]),
        ("H5Dget_offset", ctypes.c_uint64, [_HID]),
        ("H5Dwrite", _HERR, [_HID, _HID, _HID, _HID, _HID, ctypes.c_void_p]),
        ("H5Dclose", _HERR, [_HID]),
        ("H5Sselect_hyperslab", _HERR,
         [_HID, ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]),
    ):
        fn = getattr(lib, name)
        fn.restype = res
        fn.argtypes = args


LIB: Any = _find_library()
if LIB is not None:
    try:
        _declare(LIB)
        _SCALAR_SPACE: int = int(LIB.H5Screate(_S_SCALAR))
        if _SCALAR_SPACE < 0:
            raise H5CallError("H5Screate failed")
        _ONE = ctypes.c_uint64(1)
        _ZERO = ctypes.c_uint64(0)
        _ONE_SPACE: int = int(LIB.H5Screate_simple(1, ctypes.byref(_ONE), None))  # 1 element
        if _ONE_SPACE < 0:
            raise H5CallError("H5Screate_simple failed")
    except (AttributeError, H5CallError):
        LIB = None

# file types (h5py's TypeIDs stay alive as module attributes; their ids are what we pass)
_T_I64 = h5t.STD_I64LE
_T_I32 = h5t.STD_I32LE
_T_U32 = h5t.STD_U32LE
_T_U8 = h5t.STD_U8LE
_T_F64 = h5t.IEEE_F64LE
_T_STR = h5t.py_create(L.STR_DTYPE, logical=True)
_T_BOOL = h5t.py_create(L.BOOL_DTYPE, logical=True)
I64: Final = int(_T_I64.id)
I32: Final = int(_T_I32.id)
U32: Final = int(_T_U32.id)
U8: Final = int(_T_U8.id)
F64: Final = int(_T_F64.id)
STR: Final = int(_T_STR.id)
BOOL: Final = int(_T_BOOL.id)

# one reusable buffer per memory type (calls are serialized by H5_LOCK)
_BUF: Final[dict[int, Any]] = {
    I64: ctypes.c_int64(),
    I32: ctypes.c_int32(),
    U32: ctypes.c_uint32(),
    F64: ctypes.c_double(),
    BOOL: ctypes.c_int8(),  # HDF5 enum FALSE/TRUE over int8, as h5py writes numpy bools
    STR: ctypes.c_char_p(),  # variable-length string: a char* per element
}
_REF: Final = {tid: ctypes.addressof(buf) for tid, buf in _BUF.items()}


def scalar_attr(loc: int, name: bytes, tid: int, value: int | float | bytes) -> None:
    """Create scalar attribute ``name`` of file type ``tid`` (one of the constants above) on
    object ``loc`` and write ``value`` (an int, a float for F64, UTF-8 bytes for STR)."""
    _BUF[tid].value = value
    aid = LIB.H5Acreate2(loc, name, tid, _SCALAR_SPACE, _P_DEFAULT, _P_DEFAULT)
    if aid < 0:
        raise H5CallError(f"cannot create attribute {name.decode(errors='replace')!r}")
    try:
        if LIB.H5Awrite(aid, tid, _REF[tid]) < 0:
            raise H5CallError(f"cannot write attribute {name.decode(errors='replace')!r}")
    finally:
        LIB.H5Aclose(aid)


def create_group(loc: int, name: bytes, gcpl: int) -> int:
    """A new group ``name`` under ``loc``; returns its handle (close with close_group)."""
    gid = int(LIB.H5Gcreate2(loc, name, _P_DEFAULT, gcpl, _P_DEFAULT))
    if gid < 0:
        raise H5CallError(f"cannot create group {name.decode(errors='replace')!r}")
    return gid


def close_group(gid: int) -> None:
    _gclose(_Id(gid))


def raw_dataset(loc: int, name: bytes, nbytes: int, dcpl: int, data: int = 0) -> int | None:
    """A 1-D uint8 dataset of ``nbytes`` under ``loc``, created with ``dcpl`` (contiguous);
    with ``data`` (the address of ``nbytes`` bytes) they are written with H5Dwrite (the GIL
    released: that is a system call). Returns the file offset of the raw bytes (None when
    the dataset has no file space)."""
    did = _create_u8(loc, name, nbytes, dcpl)
    cdid = _Id(did)
    try:
        if data and nbytes and _dwrite_io(cdid, _C_U8, _C_ALL, _C_ALL, _C_DEFAULT,
                                          _C_PTR(data)) < 0:
            raise H5CallError(f"cannot write dataset {name.decode(errors='replace')!r}")
        offset = int(_dget_offset(cdid))
    finally:
        LIB.H5Dclose(did)
    return None if offset == _HADDR_UNDEF or nbytes == 0 else offset


def raw_dataset_allocated(loc: int, name: bytes, nbytes: int, dcpl: int, first: int
                          ) -> tuple[int, int]:
    """Like :func:`raw_dataset` with ``nbytes`` > 0, but H5Dwrite writes only the first byte
    (value ``first``): that allocates the whole contiguous storage exactly where a full write
    would (after the group's and the dataset's metadata); the caller writes all ``nbytes``
    at the returned file offset itself (pwrite). Returns (dataset handle, offset): the byte
    waits in the dataset's sieve buffer (no system call) until :func:`close_dataset`."""
    did = _create_u8(loc, name, nbytes, dcpl)
    cdid = _Id(did)
    try:
        _FIRST.value = first
        if (_select_hyperslab(_C_SPACE, _C_SELECT_SET, _ZERO_REF, None, _ONE_REF, None) < 0
                or _dwrite(cdid, _C_U8, _C_ONE_SPACE, _C_SPACE, _C_DEFAULT, _FIRST_REF) < 0):
            raise H5CallError(f"cannot write dataset {name.decode(errors='replace')!r}")
        offset = int(_dget_offset(cdid))
        if offset == _HADDR_UNDEF:
            raise H5CallError(f"dataset {name.decode(errors='replace')!r} has no space")
    except BaseException:
        LIB.H5Dclose(did)
        raise
    return did, offset


def close_dataset(did: int) -> None:
    """Close a dataset handle (writing what its sieve buffer holds: the GIL is released)."""
    if LIB.H5Dclose(did) < 0:
        raise H5CallError("cannot close a dataset")


def _create_u8(loc: int, name: bytes, nbytes: int, dcpl: int) -> int:
    """H5Dcreate2 of a 1-D uint8 dataset of ``nbytes`` (the reusable dataspace ``_SPACE``
    set to that extent, all selected); returns the dataset handle."""
    _DIMS.value = nbytes
    if _set_extent_simple(_C_SPACE, _C_ONE_RANK, _DIMS_REF, None) < 0:
        raise H5CallError(f"cannot make a dataspace of {nbytes} bytes")
    did = _dcreate(_Id(loc), name, _C_U8, _C_SPACE, _C_DEFAULT, _Id(dcpl), _C_DEFAULT).value
    if did < 0:
        raise H5CallError(f"cannot create dataset {name.decode(errors='replace')!r}")
    return did


# The per-message path calls function pointers declared without argtypes with ctypes
# instances (ctypes then converts nothing: ~40% less time per call than ints through
# argtypes; every argument is a c_int64 / c_void_p instance or bytes (char*), so no int is
# ever narrowed to a C int). Handles come back as _Id instances (a c_int64 subclass is not
# converted to int) and are passed on as they are. The calls that never make a system call
# (the metadata goes to the cache and reaches the file at a flush; the 1-byte H5Dwrite of
# raw_dataset_allocated lands in the dataset's sieve buffer) come from a PyDLL handle of
# the same library, which keeps the GIL: a CDLL call releases and retakes it, and with the
# write-behind thread waiting for it each of the ~35 calls of a message became a futex
# wake-up and often a hand-over of the GIL back and forth. H5Dwrite of whole payloads and
# H5Dclose (which writes the sieve buffer and may wait for the file's inode lock while the
# write-behind thread writes) go through the CDLL handle and release it.
class _Id(ctypes.c_int64):
    """A libhdf5 handle (hid_t) as a function result: kept as a ctypes instance."""


if LIB is not None:
    _PY = ctypes.PyDLL(LIB._name)

    def _fn(dll: Any, name: str, res: Any) -> Any:
        fn = dll[name]
        fn.restype = res
        return fn

    _gcreate = _fn(_PY, "H5Gcreate2", _Id)
    _gclose = _fn(_PY, "H5Gclose", _HERR)
    _acreate = _fn(_PY, "H5Acreate2", _Id)
    _awrite = _fn(_PY, "H5Awrite", _HERR)
    _aclose = _fn(_PY, "H5Aclose", _HERR)
    _set_extent_simple = _fn(_PY, "H5Sset_extent_simple", _HERR)
    _select_hyperslab = _fn(_PY, "H5Sselect_hyperslab", _HERR)
    _dcreate = _fn(_PY, "H5Dcreate2", _Id)
    _dwrite = _fn(_PY, "H5Dwrite", _HERR)  # of the first byte only (sieve buffer)
    _dwrite_io = _fn(LIB, "H5Dwrite", _HERR)  # of whole payloads (a system call)
    _dget_offset = _fn(_PY, "H5Dget_offset", ctypes.c_uint64)
    _ocopy = _fn(_PY, "H5Ocopy", _HERR)
    _gopen = _fn(_PY, "H5Gopen2", _Id)
    _aopen = _fn(_PY, "H5Aopen", _Id)
    _ldelete = _fn(_PY, "H5Ldelete", _HERR)
    _C_DEFAULT = _HID(_P_DEFAULT)
    _C_ALL = _HID(0)  # H5S_ALL
    _C_PTR = ctypes.c_void_p
    _C_ONE_RANK = ctypes.c_int(1)
    _C_SELECT_SET = ctypes.c_int(0)  # H5S_SELECT_SET
    _C_U8 = _HID(U8)
    _C_ONE_SPACE = _HID(_ONE_SPACE)
    _SPACE_ID: int = int(LIB.H5Screate_simple(1, ctypes.byref(_ONE), None))  # reused
    if _SPACE_ID < 0:
        LIB = None
    _C_SPACE = _HID(_SPACE_ID)
    _DIMS = ctypes.c_uint64()
    _DIMS_REF = ctypes.byref(_DIMS)
    _ZERO_REF = ctypes.byref(_ZERO)
    _ONE_REF = ctypes.byref(_ONE)
    _FIRST = ctypes.c_uint8()
    _FIRST_REF = ctypes.c_void_p(ctypes.addressof(_FIRST))
    _C_SCALAR = _HID(_SCALAR_SPACE)
    # file type -> (its handle as an argument, the memory buffer, the buffer's address)
    _ARG: dict[int, tuple[Any, Any, Any]] = {
        tid: (_HID(tid), buf, ctypes.c_void_p(ctypes.addressof(buf))) for tid, buf in _BUF.items()
    }

Attr = tuple[bytes, int, int | float | bytes]  # (name, file type constant, value)


def group_with_attrs(loc: int, name: bytes, gcpl: int, attrs: Sequence[Attr]) -> int:
    """A new group ``name`` under ``loc`` with scalar attributes ``attrs`` (as
    :func:`scalar_attr` writes them, in order); returns its handle (close with
    :func:`close_group`)."""
    acreate, awrite, aclose, dflt = _acreate, _awrite, _aclose, _C_DEFAULT
    g = _gcreate(_Id(loc), name, dflt, _Id(gcpl), dflt)
    if g.value < 0:
        raise H5CallError(f"cannot create group {name.decode(errors='replace')!r}")
    space, arg = _C_SCALAR, _ARG
    try:
        for aname, tid, value in attrs:
            ctid, buf, ref = arg[tid]
            buf.value = value
            aid = acreate(g, aname, ctid, space, dflt, dflt)
            if aid.value < 0:
                raise H5CallError(f"cannot create attribute {aname.decode(errors='replace')!r}")
            ok = awrite(aid, ctid, ref) >= 0
            aclose(aid)
            if not ok:
                raise H5CallError(f"cannot write attribute {aname.decode(errors='replace')!r}")
    except BaseException:
        _gclose(g)
        raise
    return g.value


# Groups made from templates. A group with its attributes made by H5Gcreate2 and one
# H5Acreate2 / H5Awrite / H5Aclose per attribute costs ~100 us for an image's ten; H5Ocopy
# of a group holding the same attributes, from an in-memory file, then H5Awrite of the few
# that change per message costs ~55 (end to end: scripts/bench_fig4.py --ab-templates).
# The copy has the same attributes in the same (native) order with the same types
# (variable-length strings are written into the destination file's global heap as H5Awrite
# would) and the same object header version (the template file has the output file's
# library version bounds); only its object header is laid out in one piece where the
# direct way grows it (a continuation chunk). The changing attributes of a template stay
# open and get each message's values before the copy (~7 us less than opening them in the
# copy). Measured in the writer per 600 KiB message (payload writes stubbed out,
# interleaved, 30 runs of 250 MiB): 160 -> 111 us median; a template holding the raw
# dataset too (unallocated) saved nothing more (its H5Dopen2 and extent cost what
# H5Dcreate2 does).
TEMPLATES_MAX: Final = 32  # templates a GroupTemplates keeps (least recently used dropped)
_TEMPLATE_FILES = itertools.count()


@dataclass(slots=True)
class _Template:
    name: bytes  # of the template group in the template file
    attrs: list[Any]  # its open attributes that change per message: (handle, type, buffer)


class GroupTemplates:
    """A bounded cache of template groups in a private in-memory HDF5 file (core driver, no
    backing store: nothing of it reaches a disk or the output file), from which
    :meth:`group` makes groups by copying. Call under :data:`recorder.h5lock.H5_LOCK`;
    :meth:`close` when done (the writer closes it with its file)."""

    def __init__(self, gcpl: int, libver: tuple[int, int], limit: int = TEMPLATES_MAX
                 ) -> None:
        """``gcpl`` and ``libver`` (low, high): those of the output file, so the copies'
        object headers are of its version."""
        fapl = h5p.create(h5p.FILE_ACCESS)
        fapl.set_libver_bounds(*libver)
        fapl.set_fapl_core(64 << 10, False)
        name = f"sensorvault-templates-{os.getpid()}-{next(_TEMPLATE_FILES)}".encode()
        self._fid: Any = h5f.create(name, h5f.ACC_EXCL, fapl=fapl)
        self._root: Any = h5g.open(self._fid, b"/")
        self._croot = _HID(self._root.id)
        self._gcpl = gcpl
        self._limit = max(1, limit)
        self._cache: dict[Hashable, _Template] = {}  # least recently used first
        self._made = itertools.count()

    def __len__(self) -> int:
        return len(self._cache)

    def group(self, loc: int, name: bytes, key: Hashable, attrs: Callable[[], Sequence[Attr]],
              changed: Sequence[Attr]) -> int:
        """A new group ``name`` under ``loc`` equal to ``group_with_attrs(loc, name, gcpl,
        attrs())`` when every attribute not in ``changed`` depends only on ``key``: the
        template of ``key`` (made from ``attrs()`` when there is none) gets the values of
        ``changed`` (attributes of ``attrs()`` by name and type; the same names in the same
        order for every call with this key) and is copied. Returns the new group's handle
        (close with :func:`close_group`)."""
        cache = self._cache
        t = cache.pop(key, None)
        if t is None:
            t = self._make(attrs(), changed)
        cache[key] = t  # most recently used last
        for (aid, ctid, buf, ref), (aname, _, value) in zip(t.attrs, changed, strict=True):
            buf.value = value
            if _awrite(aid, ctid, ref) < 0:
                raise H5CallError(f"cannot write attribute {aname.decode(errors='replace')!r}")
        cloc, dflt = _Id(loc), _C_DEFAULT
        if _ocopy(self._croot, t.name, cloc, name, dflt, dflt) < 0:
            raise H5CallError(f"cannot copy a template to {name.decode(errors='replace')!r}")
        g = _gopen(cloc, name, dflt)
        if g.value < 0:
            raise H5CallError(f"cannot open group {name.decode(errors='replace')!r}")
        return g.value

    def _make(self, attrs: Sequence[Attr], changed: Sequence[Attr]) -> _Template:
        cache = self._cache
        while len(cache) >= self._limit:
            self._drop(cache.pop(next(iter(cache))))
        t = _Template(b"t%d" % next(self._made), [])
        g = _Id(group_with_attrs(self._root.id, t.name, self._gcpl, attrs))
        try:
            for aname, tid, _ in changed:
                aid = _aopen(g, aname, _C_DEFAULT)
                if aid.value < 0:
                    raise H5CallError(
                        f"cannot open attribute {aname.decode(errors='replace')!r}")
                t.attrs.append((aid, *_ARG[tid]))
        except BaseException:
            self._drop(t)
            raise
        finally:
            _gclose(g)
        return t

    @staticmethod
    def _close_attrs(t: _Template) -> None:
        for aid, *_ in t.attrs:
            _aclose(aid)
        t.attrs = []

    def _drop(self, t: _Template) -> None:
        self._close_attrs(t)
        if _ldelete(self._croot, t.name, _C_DEFAULT) < 0:
            raise H5CallError("cannot drop a template")

    def close(self) -> None:
        """Close the template file (its memory is freed). Idempotent."""
        if self._fid is None:
            return
        cache, self._cache = self._cache, {}
        for t in cache.values():
            self._close_attrs(t)
        self._root.close()
        self._fid.close()
        self._fid = None
