"""Make a project file readable and indexable again after its writer died.

Steps of :func:`recover`:

1. Superblock v2/v3 "open for write" status flags (left by a libhdf5 writer that was
   killed) are cleared and the superblock checksum recomputed (``recorder.superblock``);
   ``h5clear -s`` is the fallback when the file still refuses to open.
2. A file shorter than its superblock's end-of-file address (truncated) is padded with zero
   bytes to that address; raw data that was in the lost tail counts as lost.
3. A read-only pass checks every data group (attributes, datasets, raw data location).
   Groups that do not read are moved (never deleted) to ``/sensorvault/quarantine``;
   transform groups get ``size`` lowered to the rows that read.
4. The summary tables are rewritten from a scan, the root attribute ``sensorvault_recovered``
   is set, and the file is closed cleanly.

A file closed cleanly (or recovered before) with nothing to repair is left unchanged.
A readable message is never removed.

With the writer's journal beside the file (``<file>.h5.journal``, ``recorder.journal``) the
repaired file is checked against it and, when the repair fails or misses a journaled
message, rebuilt from it (``recorder.rebuild``): a kill inside a flush loses nothing flushed.
"""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import os
import shutil
import subprocess
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from recorder import layout as L
from recorder.errors import LayoutError, RecoverError
from recorder.h5lock import H5_LOCK
from recorder.h5reader import ProjectReader, describe_open_error, require_file
from recorder.h5writer import open_crash_safe, write_summary_table
from recorder.superblock import clear_status_flags, read_superblock

_DATA_TOPS = (L.GROUP_IMAGES, L.GROUP_POINTCLOUDS, L.GROUP_INTRINSICS)
_TF_TOPS = (L.GROUP_TF, L.GROUP_TF_STATIC)


@dataclass(slots=True)
class RecoverResult:
    path: str
    needed_repair: bool
    message: str
    images: int = 0
    pointclouds: int = 0
    intrinsics: int = 0
    transforms: int = 0  # transform rows kept (tf + tf_static)
    tf_series: int = 0
    flags_cleared: bool = False
    padded_bytes: int = 0  # zero bytes appended to a truncated file
    quarantined: list[str] = field(default_factory=list)  # original paths set aside
    dropped: list[str] = field(default_factory=list)  # damaged metadata: left unreachable
    tf_rows_dropped: int = 0
    journal: str = ""  # "" (none), "verified" (repair kept all), "rebuilt" (replayed)
    journal_messages: int = 0  # messages the journal holds
    damaged_copy: str = ""  # the damaged original kept beside a rebuilt file
    salvaged_extra: int = 0  # messages carried over beyond the journal
    journal_lost: list[str] = field(default_factory=list)  # journaled, raw bytes unreadable

    @property
    def messages_kept(self) -> int:
        """Images + point clouds + intrinsics + transform rows: comparable to
        ``ProjectWriter.messages_written``."""
        return self.images + self.pointclouds + self.intrinsics + self.transforms

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["messages_kept"] = self.messages_kept
        return out


def _is_ours(version: object) -> bool:
    text = version.decode() if isinstance(version, bytes) else str(version or "")
    return text.startswith(L.LAYOUT_VERSION_PREFIX)


def _try_open_ro(path: Path) -> tuple[bool, str]:
    """(opens, reason) for a read-only open attempt."""
    with H5_LOCK:
        try:
            h5py.File(os.fspath(path), "r").close()
        except (OSError, ValueError) as err:
            return False, describe_open_error(path, err)
    return True, ""


def _damaged(path: Path, err: BaseException) -> RecoverError:
    """The error for a file whose own metadata (root group, object headers) is damaged:
    recover repairs crash damage (status flags, a short tail), not overwritten bytes."""
    cause = err.__cause__ if isinstance(err, LayoutError) else err
    return RecoverError(
        f"{path}: cannot recover: the file's metadata is damaged ({cause}); "
        f"nothing was changed"
    )


@contextlib.contextmanager
def _exclusive(path: Path) -> Iterator[None]:
    """Hold an exclusive flock on ``path`` (libhdf5 writers hold one while the file is
    open), so a file still being written is never patched."""
    try:
        fh = open(path, "rb")  # noqa: SIM115 - held for the duration of the block
    except OSError as err:
        raise RecoverError(f"{path}: cannot open: {err}") from err
    try:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            raise RecoverError(
                f"{path}: in use by another process (a writer still running?); "
                f"stop it before recovering"
            ) from err
        yield
    finally:
        fh.close()


def _h5clear(path: Path) -> bool:
    exe = shutil.which("h5clear")
    if exe is None:
        return False
    done = subprocess.run(
        [exe, "-s", os.fspath(path)], capture_output=True, text=True, check=False, timeout=60
    )
    return done.returncode == 0


def recover(path: str | os.PathLike[str]) -> RecoverResult:
    """Repair ``path`` in place; see the module docstring (and :mod:`recorder.rebuild` for
    files with a journal)."""
    p = require_file(path)
    if L.journal_path(p).exists():
        from recorder.rebuild import recover_with_journal

        return recover_with_journal(p, repair)
    return repair(p)


def repair(p: Path) -> RecoverResult:
    """The repair in place (steps 1-4 of the module docstring), journal or not."""
    try:
        sb = read_superblock(p)
    except OSError as err:
        raise RecoverError(f"{p}: cannot read: {err}") from err
    if sb is None:
        raise LayoutError(f"{p}: not an HDF5 file (no superblock signature)")
    with _exclusive(p):
        pass  # refuse early while a writer still holds the file
    result = RecoverResult(path=os.fspath(p), needed_repair=False, message="")
    size = p.stat().st_size
    flags_set = sb.version in (2, 3) and sb.status_flags != 0
    truncated = size < sb.stored_eof

    if not flags_set and not truncated:
        opens, reason = _try_open_ro(p)
        if opens:
            try:
                with ProjectReader(p) as r:
                    closed = bool(r.root_attr(L.ATTR_CLOSED_CLEANLY, False))
                    recovered = bool(r.root_attr(L.ATTR_RECOVERED, False))
                    ours = _is_ours(r.root_attr(L.ATTR_VERSION, ""))
                    if closed or recovered or not ours:
                        _count(r, result)
                        state = "closed cleanly" if closed else "recovered before"
                        if not ours:
                            state = "readable (not written by sensorvault)"
                        result.message = f"nothing to recover: {p} is {state}"
                        return result
            except LayoutError as err:
                if err.__cause__ is None:
                    raise  # not a project file: said as it is
                raise _damaged(p, err) from err
            except (KeyError, OSError, RuntimeError, ValueError) as err:
                raise _damaged(p, err) from err

    result.needed_repair = True
    try:
        with _exclusive(p):
            if flags_set:
                result.flags_cleared = clear_status_flags(p)
            if truncated:
                os.truncate(p, sb.stored_eof)
                result.padded_bytes = sb.stored_eof - size
    except OSError as err:
        raise RecoverError(f"{p}: cannot repair the superblock / length: {err}") from err
    opens, reason = _try_open_ro(p)
    if not opens and "open for writing" in reason and _h5clear(p):
        result.flags_cleared = True
        opens, reason = _try_open_ro(p)
    if not opens:
        raise RecoverError(f"{p}: still not readable after repair: {reason}")

    valid_size = size if truncated else None
    bad: list[str] = []
    damaged: set[str] = set()
    tf_rows: dict[str, int] = {}
    try:
        with ProjectReader(p) as r:
            _check_groups(r, valid_size, bad, damaged, tf_rows)
            tables = r.scan_tables(skip=set(bad))
    except LayoutError as err:
        raise RecoverError(f"cannot recover: {err}") from err
    except (OSError, RuntimeError, KeyError, ValueError) as err:
        raise RecoverError(f"cannot recover {p}: {err}") from err

    with H5_LOCK:
        try:
            f = open_crash_safe(p)
        except OSError as err:
            raise RecoverError(f"{p}: cannot open for writing: {err}") from err
        try:
            _apply(f, bad, damaged, tf_rows, tables, result)
        except (OSError, ValueError, KeyError, RuntimeError) as err:
            raise RecoverError(f"{p}: repair failed: {err}") from err
        finally:
            f.close()

    result.quarantined = [b for b in bad if b not in result.dropped]
    with ProjectReader(p) as r:
        _count(r, result)
    parts = [
        f"kept {result.messages_kept} messages ({result.images} images, "
        f"{result.pointclouds} point clouds, {result.intrinsics} intrinsics, "
        f"{result.transforms} transforms)"
    ]
    if result.quarantined:
        parts.append(
            f"set aside {len(result.quarantined)} unreadable groups under /{L.GROUP_QUARANTINE}"
        )
    if result.dropped:
        parts.append(f"dropped {len(result.dropped)} groups with damaged metadata")
    if result.flags_cleared:
        parts.append("cleared the open-for-write flags")
    if result.padded_bytes:
        parts.append(f"padded {result.padded_bytes} missing bytes")
    result.message = f"recovered {p}: " + ", ".join(parts)
    return result


def _check_groups(
    r: ProjectReader,
    valid_size: int | None,
    bad: list[str],
    damaged: set[str],
    tf_rows: dict[str, int],
) -> None:
    """Fill ``bad`` with every group that does not read, ``damaged`` with those among them
    whose object headers do not even parse, ``tf_rows`` with the readable rows per tf group."""
    for top in (*_DATA_TOPS, *_TF_TOPS):
        for name in r.group_names(top):
            path = f"/{top}/{name}"
            if r.sound(top, name) is not None:
                bad.append(path)
                damaged.add(path)
            elif r.verify(top, name, valid_size) is not None:
                bad.append(path)
            elif top in _TF_TOPS:
                tf_rows[path] = r.tf_valid_rows(top, name, valid_size)


def _apply(
    f: h5py.File,
    bad: list[str],
    damaged: set[str],
    tf_rows: dict[str, int],
    tables: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    result: RecoverResult,
) -> None:
    by_top: dict[str, set[str]] = {}
    for path in bad:
        top, name = path.strip("/").split("/", 1)
        by_top.setdefault(top, set()).add(name)
    for top, names in by_top.items():
        broken = {n for n in names if f"/{top}/{n}" in damaged}
        try:
            # readable headers, lost data / missing attributes: set aside under quarantine
            for name in sorted(names - broken):
                target_parent = f.require_group(f"{L.GROUP_QUARANTINE}/{top}")
                target, n = name, 1
                while target in target_parent:
                    target = f"{name}~{n}"
                    n += 1
                f.move(f"/{top}/{name}", f"/{L.GROUP_QUARANTINE}/{top}/{target}")
        except (OSError, ValueError, KeyError, RuntimeError):
            broken = set(names)  # a move failed: treat the rest as damaged
        left = set(f[top]) & broken
        # damaged headers: libhdf5 cannot move or delete a link without touching its
        # object's header, so rebuild the parent group from the readable members.
        if left and _rebuild_without(f, top, left):
            result.dropped.extend(f"/{top}/{n}" for n in sorted(left))
    for path, rows in tf_rows.items():
        g = f[path]
        old = int(g.attrs.get(L.ATTR_TF_SIZE, 0))
        if rows != old:
            g.attrs.create(L.ATTR_TF_SIZE, np.uint64(rows), dtype=L.DTYPE_TF_SIZE)
            result.tf_rows_dropped += max(0, old - rows)
    summary = f.require_group(L.GROUP_SUMMARY)
    for name, table in zip(
        (L.SUMMARY_IMAGES, L.SUMMARY_POINTCLOUDS, L.SUMMARY_INTRINSICS, L.SUMMARY_LABELS),
        tables,
        strict=True,
    ):
        write_summary_table(summary, name, table)
    f.attrs.create(L.ATTR_RECOVERED, True, dtype=L.BOOL_DTYPE)
    f.flush()


def _pin(obj: h5py.HLObject) -> bool:
    """Raise an object's reference count by one (H5Oincr_refcount, which h5py does not
    wrap), so unlinking it later does not delete it -- deleting a group would touch the
    damaged headers of its members. True on success."""
    try:
        with open("/proc/self/maps") as fh:
            libs = sorted(
                {
                    line.split()[-1]
                    for line in fh
                    if "libhdf5" in line and "libhdf5_hl" not in line and "/" in line
                }
            )
        for lib_path in libs:
            lib = ctypes.CDLL(lib_path)
            fn = lib.H5Oincr_refcount
            fn.argtypes = [ctypes.c_int64]
            fn.restype = ctypes.c_int
            return bool(fn(obj.id.id) >= 0)
    except (OSError, AttributeError):
        return False
    return False


def _rebuild_without(f: h5py.File, top: str, bad: set[str]) -> bool:
    """Replace group ``top`` by a new group holding its readable members.

    The old group is left unreachable (pinned, so its damaged members are never touched)
    when possible, else set aside whole under the quarantine group. Returns True when the
    old group was left unreachable.
    """
    old = f[top]
    fresh_name = f"/{top}~rebuilt"
    if fresh_name in f:
        del f[fresh_name]
    fresh = f.create_group(fresh_name)
    for name in list(old):
        if name not in bad:
            fresh[name] = old[name]  # a second hard link to the same, readable object
    if _pin(old):
        del f[top]
        f.move(fresh_name, f"/{top}")
        return True
    parent = f.require_group(L.GROUP_QUARANTINE)
    target, n = f"{top}~all", 1
    while target in parent:
        target = f"{top}~all~{n}"
        n += 1
    f.move(f"/{top}", f"/{L.GROUP_QUARANTINE}/{target}")
    f.move(fresh_name, f"/{top}")
    return False


def _count(r: ProjectReader, result: RecoverResult) -> None:
    result.images = len(r.image_uuids()) + len(r.packed_image_uuids())
    result.pointclouds = len(r.pointcloud_uuids())
    result.intrinsics = len(r.intrinsics_uuids())
    series = r.transforms()
    result.tf_series = len(series)
    result.transforms = int(sum(len(s.stamps_ns) for s in series))
