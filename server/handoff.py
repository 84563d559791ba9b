"""Receiving handed-off project files: upload sessions, verification, atomic placement.

One upload is one ``<uuid>.h5`` project file of a given size, verified by the digest of its
whole content: sha256 (every client), or BLAKE3 when the client chose it from the algorithms
:meth:`HandoffService.status` lists (then its chunks carry no crc32 and a resume states the
digest of the held bytes, see :data:`DIGEST_ALGORITHMS`). An upload is known by its *key*:
the digest when the header declares it, or else the project uuid of its name -- the client
then hashes while it streams and sends the digest with its last chunk (no pass over the
whole file before the first byte is sent). The flow on the server::

    status(sha256, size[, name]) -> bytes already held for this upload (resume point), or
                                "complete" when this exact file is already served;
                                without a digest: "project exists" when a project of this
                                name is served (ask again with the digest)
    begin(header, offset)    -> UploadSession (offset = the resume point, or less)
    session.write(off, data, crc32) ... in offset order
    session.commit(sha256)   -> HandoffResult (verified, in place, loaded and indexed)

Guarantees:

- What arrives is appended to ``DATA/.incoming/<key>-<size>.part``; the loader only loads
  ``<uuid>.h5`` files in DATA itself, so nothing half-received is ever served.
- A chunk whose crc32 does not match (sha256 uploads), a whole file whose digest does not
  match, or a BLAKE3 resume whose ``resume_digest`` differs from the held bytes rejects the
  upload (``UploadCorrupted``) and discards the partial file.
- The file must open as a project in the layout (``ProjectReader.index_tables``) before it is
  placed; the project uuid is the stem of the declared name, validated with
  ``layout.project_uuid_from_filename`` -- a path-like name (``../x``, ``/etc/passwd``) is
  rejected, and every path is built from a canonical uuid or a hex digest, never from input.
- Placement is atomic and never overwrites: a hard link from the partial file to
  ``DATA/<uuid>.h5`` (fails when the name exists), then the partial is unlinked and the
  directory fsynced. Same uuid with other content -> ``AlreadyExists``; the same file again
  -> ``already_present`` (one project, nothing changed).
- A newer session for the same upload (a client that reconnected before the server noticed
  the old stream died) takes over; the old one fails at its next write.

The module does no gRPC; its only file operations live in :class:`IncomingStorage`.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import re
import shutil
import threading
import time
import zlib
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, Protocol

import blake3

from recorder import layout
from recorder.fsync import fsync_path, start_writeback
from server.errors import (
    AlreadyExists,
    FailedPrecondition,
    InvalidArgument,
    LoadFailed,
    PermissionDenied,
    ResourceExhausted,
    ServerError,
)

MIB = 1 << 20
GIB = 1 << 30
# what the client sends per message: 1 MiB streamed faster end to end than 2, 4, 8 or 16 MiB
# (bench_handoff on the 2-core VM: shorter pipeline fill and drain, same CPU per byte)
CHUNK_SIZE = 1 * MIB
DEFAULT_MAX_UPLOAD_BYTES = 64 * GIB
INCOMING_DIR = ".incoming"
PART_SUFFIX = ".part"
DONE_SUFFIX = ".done"
DEFAULT_STALE_SECONDS = 30 * 24 * 3600  # partial uploads untouched this long are removed

_SHA256_RE = re.compile(r"[0-9a-f]{64}")
SHA256, BLAKE3 = "sha256", "blake3"
# What the server verifies: sha256 (every client and server) and BLAKE3, which hashes ~4-7x
# faster here (the digest was the largest CPU cost of a handoff). A BLAKE3 upload's chunks
# carry no crc32: the whole-file digest is checked before placing, and a resume states the
# digest of the part the server holds (checked against those bytes before appending).
DIGEST_ALGORITHMS = (SHA256, BLAKE3)
# Each session hashes its chunks in order in a thread of its own, beside the crc32 check and
# the file write (hashlib and zlib release the GIL on large buffers); at most this many
# chunks' sha256 updates may be pending while the next chunks are checked and written.
HASH_BACKLOG = 4
WRITEBACK_BYTES = 8 * MIB  # received bytes between two starts of their writeback (write)
_HASH_BLOCK = 8 * MIB
_DISK_FULL_ERRNOS = (errno.ENOSPC, errno.EFBIG, errno.EDQUOT)


class UploadCorrupted(LoadFailed):
    """The bytes received differ from what the client sent (chunk crc32 or file digest)."""


class Hasher(Protocol):
    def update(self, data: bytes | memoryview, /) -> object: ...

    def hexdigest(self) -> str: ...


def new_hasher(algorithm: str) -> Hasher:
    """An empty hash object of ``algorithm`` (sha256 or blake3; one thread per object: the
    chunks are ~1 MiB and both cores are busy with the transfer)."""
    if algorithm == BLAKE3:
        return blake3.blake3()
    return hashlib.sha256()


def file_sha256(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def file_digest(path: Path, algorithm: str = SHA256) -> str:
    """The hex digest of the whole file ``path`` in ``algorithm`` (sha256 or blake3)."""
    if algorithm == SHA256:
        return file_sha256(path)
    digest = blake3.blake3(max_threads=blake3.blake3.AUTO)  # one large pass: all cores
    with open(path, "rb") as f:
        while block := f.read(_HASH_BLOCK):
            digest.update(block)
    return digest.hexdigest()


# ---------------------------------------------------------------- pure checks


@dataclass(frozen=True, slots=True)
class UploadHeader:
    name: str  # declared file name, `<uuid>.h5`
    sha256: str  # lowercase hex digest of the whole file; "" = sent with the last chunk
    size: int  # bytes
    digest_algorithm: str = ""  # "" / "sha256", or "blake3" (digest with the last chunk)
    resume_digest: str = ""  # blake3: digest of the bytes before the first offset

    @property
    def algorithm(self) -> str:
        return self.digest_algorithm or SHA256


@dataclass(frozen=True, slots=True)
class UploadStatus:
    received_bytes: int
    complete: bool = False
    project_uuid: str = ""
    rejection: Exception | None = None  # why the last session of this upload was rejected
    project_exists: bool = False  # asked without a digest: a project of this name is served
    digest_algorithms: tuple[str, ...] = ()  # besides sha256, what the server verifies


def validate_digest(sha256: str, size: int) -> None:
    if not _SHA256_RE.fullmatch(sha256):
        raise InvalidArgument(f"sha256 must be 64 lowercase hex digits, got {sha256[:80]!r}")
    if size <= 0:
        raise InvalidArgument(f"file size must be positive, got {size}")


def project_uuid_of_name(name: str) -> str:
    """The project uuid declared by an uploaded file's name; InvalidArgument for anything else.

    Only a bare ``<canonical uuid>.h5`` is accepted: no directory part, no other suffix.
    """
    uuid = layout.project_uuid_from_filename(name)
    if uuid is None or name != layout.file_name(uuid):
        raise InvalidArgument(
            f"upload name must be '<uuid>{layout.FILE_SUFFIX}' (canonical lowercase uuid, no "
            f"directory), got {name[:120]!r}"
        )
    return uuid


def validate_key(key: str, size: int) -> None:
    """An upload key is a sha256 hex digest or a canonical project uuid."""
    if _SHA256_RE.fullmatch(key):
        validate_digest(key, size)
        return
    try:
        canonical = layout.canonical_uuid(key)
    except ValueError:
        canonical = ""
    if canonical != key:
        raise InvalidArgument(f"sha256 must be 64 lowercase hex digits, got {key[:80]!r}")
    if size <= 0:
        raise InvalidArgument(f"file size must be positive, got {size}")


def upload_key(header: UploadHeader, project_uuid: str) -> str:
    """The digest when the header declares it, else the project uuid (digest comes last)."""
    return header.sha256 or project_uuid


def validate_header(
    header: UploadHeader, max_upload_bytes: int, algorithms: tuple[str, ...] = DIGEST_ALGORITHMS
) -> str:
    """Checks an upload header (its sha256 may be empty: sent last); returns the project uuid."""
    if header.algorithm not in algorithms or header.algorithm not in DIGEST_ALGORITHMS:
        raise InvalidArgument(
            f"digest algorithm {header.digest_algorithm[:40]!r} is not supported by this "
            f"server (supported: {', '.join(algorithms)})"
        )
    if header.resume_digest and not _SHA256_RE.fullmatch(header.resume_digest):
        raise InvalidArgument("resume_digest must be 64 lowercase hex digits")
    if header.sha256:
        validate_digest(header.sha256, header.size)
    elif header.size <= 0:
        raise InvalidArgument(f"file size must be positive, got {header.size}")
    if header.size > max_upload_bytes:
        raise ResourceExhausted(
            f"upload of {header.size} bytes exceeds the server's limit of {max_upload_bytes} bytes"
        )
    return project_uuid_of_name(header.name)


def check_position(expected_offset: int, size: int, offset: int, length: int) -> int:
    """Validates a chunk's place against the session's position; returns the next offset."""
    if offset != expected_offset:
        raise InvalidArgument(f"chunk at offset {offset}, expected offset {expected_offset}")
    end = offset + length
    if end > size:
        raise InvalidArgument(f"chunk ends at byte {end}, beyond the declared size {size}")
    return end


def check_crc(offset: int, data: bytes | memoryview, crc32: int) -> None:
    if zlib.crc32(data) != crc32:
        raise UploadCorrupted(
            f"chunk at offset {offset} ({len(data)} bytes) is corrupted: crc32 differs"
        )


def check_chunk(expected_offset: int, size: int, offset: int, data: bytes, crc32: int) -> int:
    """Validates one chunk (place and crc32); returns the next offset."""
    end = check_position(expected_offset, size, offset, len(data))
    check_crc(offset, data, crc32)
    return end


# ---------------------------------------------------------------- collaborators


class ProjectSink(Protocol):
    """Where a verified project goes: the vault that loads, indexes and serves it."""

    def add_project(self, path: Path) -> object:
        """Loads and indexes ``path`` (a placed ``<uuid>.h5``); returns its summary."""
        ...

    def project_summary(self, project_uuid: str) -> object | None:
        """The summary of a served project, or None when it is not served."""
        ...


Verifier = Callable[[Path], object]


def verify_project(path: Path) -> object:
    """Opens ``path`` as a project in the layout, reads every data group and its index tables
    (raises if any of it does not read; see :mod:`server.upload_check`)."""
    from server.upload_check import check_upload

    return check_upload(path)


@dataclass(frozen=True, slots=True)
class HandoffResult:
    project_uuid: str
    path: Path
    summary: object  # what the sink returned
    already_present: bool
    received_bytes: int  # bytes received by this session


# ---------------------------------------------------------------- file operations


class IncomingStorage:
    """The file operations of the handoff: partial files, digests, atomic placement."""

    def __init__(self, data_dir: Path) -> None:
        self.data_dir = Path(data_dir).resolve()
        self.incoming = self.data_dir / INCOMING_DIR

    def _inside(self, path: Path, folder: Path) -> Path:
        if path.parent != folder:
            raise InvalidArgument(f"refusing a path outside the data folder: {path}")
        if folder == self.incoming and self.incoming.is_symlink():
            # the folder's own name could point anywhere: never write through it
            raise PermissionDenied(
                f"{self.incoming} is a symlink; uploads go only into a real folder inside "
                "the data folder"
            )
        return path

    def part_path(self, key: str, size: int) -> Path:
        """The partial file of the upload ``key`` (a sha256 or a project uuid) and ``size``."""
        validate_key(key, size)
        return self._inside(self.incoming / f"{key}-{size}{PART_SUFFIX}", self.incoming)

    def done_path(self, sha256: str) -> Path:
        validate_digest(sha256, 1)
        return self._inside(self.incoming / f"{sha256}{DONE_SUFFIX}", self.incoming)

    def final_path(self, project_uuid: str) -> Path:
        return self._inside(self.data_dir / layout.file_name(project_uuid), self.data_dir)

    def held(self, key: str, size: int) -> int:
        try:
            return self.part_path(key, size).stat().st_size
        except FileNotFoundError:
            return 0

    def check_space(self, needed: int) -> None:
        self.incoming.mkdir(parents=True, exist_ok=True)
        free = shutil.disk_usage(self.incoming).free
        if needed > free:
            raise ResourceExhausted(f"upload needs {needed} more bytes, the disk has {free} free")

    def open_at(self, key: str, size: int, offset: int) -> BinaryIO:
        """The partial file, truncated to ``offset`` and positioned there for appending."""
        self.incoming.mkdir(parents=True, exist_ok=True)
        path = self.part_path(key, size)
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        f = os.fdopen(fd, "r+b")
        f.truncate(offset)
        f.seek(offset)
        return f

    def hash_prefix(self, key: str, size: int, length: int, algorithm: str = SHA256) -> Hasher:
        """A hash object fed with the first ``length`` bytes of the partial file."""
        digest = new_hasher(algorithm)
        if length:
            with open(self.part_path(key, size), "rb") as f:
                remaining = length
                while remaining:
                    block = f.read(min(_HASH_BLOCK, remaining))
                    if not block:
                        raise FailedPrecondition("the partial upload shrank while resuming")
                    digest.update(block)
                    remaining -= len(block)
        return digest

    def discard(self, key: str, size: int) -> None:
        self.part_path(key, size).unlink(missing_ok=True)

    def place(self, key: str, size: int, project_uuid: str) -> bool:
        """Moves the complete partial file to ``DATA/<uuid>.h5`` atomically, never overwriting.

        Returns False (and leaves everything as it was) when ``DATA/<uuid>.h5`` exists.
        """
        part = self.part_path(key, size)
        final = self.final_path(project_uuid)
        with open(part, "rb") as f:
            os.fsync(f.fileno())
        try:
            os.link(part, final)
        except FileExistsError:
            return False
        part.unlink()
        fsync_path(self.data_dir)
        fsync_path(self.incoming)
        return True

    def remove_stale_parts(self, max_age_s: float, now: float) -> list[str]:
        """Removes partial uploads not written to for ``max_age_s``; returns their names."""
        removed: list[str] = []
        if self.incoming.is_symlink():
            return removed  # never delete through a link out of the data folder
        try:
            entries = list(self.incoming.iterdir())
        except FileNotFoundError:
            return removed
        for entry in entries:
            if not entry.name.endswith(PART_SUFFIX) or not entry.is_file():
                continue
            if now - entry.stat().st_mtime >= max_age_s:
                entry.unlink(missing_ok=True)
                removed.append(entry.name)
        return sorted(removed)

    def mark_done(self, sha256: str, project_uuid: str) -> None:
        """Record (atomically) which project the upload of ``sha256`` became. Safe to call
        from several threads at once (a status check and a commit): each writes its own
        temporary file."""
        path = self.done_path(sha256)
        tmp = path.with_name(f"{path.name}.{os.getpid()}-{threading.get_ident()}.tmp")
        tmp.write_text(json.dumps({"project_uuid": project_uuid}))
        os.replace(tmp, path)

    def done_uuid(self, sha256: str) -> str | None:
        """The project a previous upload of this digest became, if its file is still there."""
        try:
            record = json.loads(self.done_path(sha256).read_text())
            project_uuid = layout.canonical_uuid(str(record["project_uuid"]))
        except (OSError, ValueError, KeyError, TypeError):
            return None
        return project_uuid if self.final_path(project_uuid).exists() else None


# ---------------------------------------------------------------- sessions


class _Slot:
    """Per-upload (digest, size) coordination: one lock, and which session owns it."""

    def __init__(self) -> None:
        self.lock = threading.RLock()
        self.generation = 0


class HandoffService:
    """Accepts uploads into ``data_dir`` and hands verified projects to ``sink``."""

    def __init__(
        self,
        data_dir: Path,
        sink: ProjectSink,
        *,
        max_upload_bytes: int = DEFAULT_MAX_UPLOAD_BYTES,
        verify: Verifier = verify_project,
        digest_algorithms: tuple[str, ...] = DIGEST_ALGORITHMS,
    ) -> None:
        self.storage = IncomingStorage(data_dir)
        self.digest_algorithms = digest_algorithms  # (SHA256,): as a server before BLAKE3
        self.sink = sink
        self.max_upload_bytes = max_upload_bytes
        self.verify = verify
        self._slots: dict[tuple[str, int], _Slot] = {}
        self._slots_lock = threading.Lock()
        self._place_lock = threading.Lock()
        self._rejections: dict[tuple[str, int], Exception] = {}

    def remove_stale(self, max_age_s: float = DEFAULT_STALE_SECONDS) -> list[str]:
        """Drops abandoned partial uploads (none is in a session: call before serving)."""
        return self.storage.remove_stale_parts(max_age_s, time.time())

    def _slot(self, key: str, size: int) -> _Slot:
        with self._slots_lock:
            return self._slots.setdefault((key, size), _Slot())

    def status(
        self, sha256: str, size: int, name: str = "", digest_algorithm: str = ""
    ) -> UploadStatus:
        """How much of an upload the server holds; with ``name``, the header is checked too.

        Without ``sha256`` (``name`` required), the upload known by its name and size.
        """
        if not sha256:
            if not name:
                raise InvalidArgument("an upload status needs the file's sha256 or its name")
            project_uuid = validate_header(UploadHeader(name, "", size), self.max_upload_bytes)
            if self.storage.final_path(project_uuid).exists():
                return UploadStatus(
                    received_bytes=0, project_exists=True, digest_algorithms=self._listed()
                )
            return self._held(project_uuid, size)
        validate_digest(sha256, size)
        done = self.storage.done_uuid(sha256)
        if name:
            header = UploadHeader(name, sha256, size, digest_algorithm)
            project_uuid = validate_header(header, self.max_upload_bytes, self.digest_algorithms)
            if done != project_uuid:
                done = None  # the same bytes under another project's name: a new upload
                self._check_target(header, project_uuid)
                if self.storage.final_path(project_uuid).exists():
                    # the served file is this one (checked above; e.g. placed by the operator):
                    # remember it, nothing to send
                    self.storage.mark_done(sha256, project_uuid)
                    done = project_uuid
        if done is not None:
            return UploadStatus(received_bytes=size, complete=True, project_uuid=done)
        return self._held(sha256, size)

    def _held(self, key: str, size: int) -> UploadStatus:
        with self._slots_lock:
            rejection = self._rejections.get((key, size))
        held = min(self.storage.held(key, size), size)
        return UploadStatus(
            received_bytes=held, rejection=rejection, digest_algorithms=self._listed()
        )

    def _listed(self) -> tuple[str, ...]:
        return tuple(a for a in self.digest_algorithms if a != SHA256)

    def record_rejection(self, header: UploadHeader, err: Exception) -> None:
        """Remembers why a session of this upload was rejected (reported by :meth:`status`)."""
        try:
            key = upload_key(header, validate_header(header, self.max_upload_bytes))
        except ServerError:
            return  # a header that never made an upload: nothing to report under its key
        with self._slots_lock:
            self._rejections[(key, header.size)] = err
            while len(self._rejections) > 1024:  # bounded: oldest first
                del self._rejections[next(iter(self._rejections))]

    def begin(self, header: UploadHeader, offset: int) -> UploadSession:
        """Starts (or resumes at ``offset``) an upload; a previous session of it is superseded."""
        project_uuid = validate_header(header, self.max_upload_bytes, self.digest_algorithms)
        key = upload_key(header, project_uuid)
        slot = self._slot(key, header.size)
        with self._slots_lock:
            self._rejections.pop((key, header.size), None)
        with slot.lock:
            slot.generation += 1
            held = min(self.storage.held(key, header.size), header.size)
            if offset > held:
                raise FailedPrecondition(
                    f"cannot resume at byte {offset}: the server holds {held} bytes of this upload"
                )
            if header.sha256:
                self._check_target(header, project_uuid)
            elif self.storage.final_path(project_uuid).exists():
                raise FailedPrecondition(
                    f"project {project_uuid} is already on the server: ask GetUploadStatus "
                    "with the file's sha256 whether it is this file"
                )
            self.storage.check_space(header.size - offset)
            hasher = self.storage.hash_prefix(key, header.size, offset, header.algorithm)
            if header.algorithm != SHA256 and offset and hasher.hexdigest() != (
                header.resume_digest
            ):
                self.storage.discard(key, header.size)
                raise UploadCorrupted(
                    f"{header.name}: the {offset} bytes held on the server differ from the "
                    "client's (resume_digest); they were discarded, upload again from byte 0"
                )
            f = self.storage.open_at(key, header.size, offset)
            return UploadSession(
                self, slot, slot.generation, header, project_uuid, key, offset, f, hasher
            )

    def _check_target(self, header: UploadHeader, project_uuid: str) -> None:
        """Fails early when another file already is this project (no point in uploading)."""
        final = self.storage.final_path(project_uuid)
        if not final.exists() or self.storage.done_uuid(header.sha256) == project_uuid:
            return
        if final.stat().st_size != header.size or (
            file_digest(final, header.algorithm) != header.sha256
        ):
            raise AlreadyExists(
                f"project {project_uuid} already exists on the server with different content"
            )

    def _finish(
        self, header: UploadHeader, key: str, project_uuid: str, received: int
    ) -> HandoffResult:
        """Verifies the complete partial file, places it, loads it (called with the slot lock);
        ``header.sha256`` is the digest (in ``header.algorithm``) the received bytes matched."""
        sha, size = header.sha256, header.size
        part = self.storage.part_path(key, size)
        try:
            self.verify(part)
        except Exception as err:
            self.storage.discard(key, size)
            raise InvalidArgument(
                f"{header.name} is not a readable project in the layout: {err}"
            ) from err
        final = self.storage.final_path(project_uuid)
        with self._place_lock:
            placed = self.storage.place(key, size, project_uuid)
            if not placed:
                same = (
                    self.storage.done_uuid(sha) == project_uuid
                    or file_digest(final, header.algorithm) == sha
                )
                self.storage.discard(key, size)
                if not same:
                    raise AlreadyExists(
                        f"project {project_uuid} already exists on the server with different "
                        "content"
                    )
            # sha256 and BLAKE3 digests share the records' names (64 hex digits; two files
            # with equal digests in different algorithms are not a practical possibility)
            self.storage.mark_done(sha, project_uuid)
            summary = None if placed else self.sink.project_summary(project_uuid)
            if summary is None:
                summary = self.sink.add_project(final)
        return HandoffResult(project_uuid, final, summary, not placed, received)

    def already_present(self, header: UploadHeader) -> HandoffResult | None:
        """The result for an upload whose exact file is already served, else None."""
        project_uuid = validate_header(header, self.max_upload_bytes)
        if not header.sha256 or self.storage.done_uuid(header.sha256) != project_uuid:
            return None
        final = self.storage.final_path(project_uuid)
        with self._place_lock:
            summary = self.sink.project_summary(project_uuid)
            if summary is None:
                summary = self.sink.add_project(final)
        return HandoffResult(project_uuid, final, summary, True, 0)


class UploadSession:
    """One stream of chunks into the partial file of one upload."""

    def __init__(
        self,
        service: HandoffService,
        slot: _Slot,
        generation: int,
        header: UploadHeader,
        project_uuid: str,
        key: str,
        offset: int,
        f: BinaryIO,
        hasher: Hasher,
    ) -> None:
        self._service = service
        self._slot = slot
        self._generation = generation
        self.header = header
        self.project_uuid = project_uuid
        self.key = key
        self.start_offset = offset
        self.offset = offset
        self._f: BinaryIO | None = f
        self._hasher = hasher
        self._check_crc = header.algorithm == SHA256  # blake3 chunks carry no crc32
        self._hash_thread = ThreadPoolExecutor(max_workers=1, thread_name_prefix="sv-digest")
        self._hashing: deque[Future[None]] = deque()  # in order: one thread
        self._written_back = offset  # writeback started up to here (see write)

    @property
    def received_bytes(self) -> int:
        return self.offset - self.start_offset

    def _own(self) -> BinaryIO:
        if self._slot.generation != self._generation or self._f is None:
            self.close()
            raise FailedPrecondition(
                f"upload of {self.header.name} was taken over by a newer session"
            )
        return self._f

    def _reject(self) -> None:
        self.close()
        self._service.storage.discard(self.key, self.header.size)

    def write(self, offset: int, data: bytes | memoryview, crc32: int | None) -> None:
        """Appends one chunk; its sha256 update runs in the session's hash thread, beside
        this crc32 check and file write and the next ones (up to :data:`HASH_BACKLOG`).

        ``crc32`` None: no per-chunk check (bulk transfers: the whole-file digest is checked
        at commit). ``data`` is hashed after this returns: it must stay unchanged until
        :data:`HASH_BACKLOG` more writes returned (or the session closed)."""
        with self._slot.lock:
            f = self._own()
            end = check_position(self.offset, self.header.size, offset, len(data))
            self._hashing.append(self._hash_thread.submit(self._update, data))
            try:
                if self._check_crc and crc32 is not None:
                    check_crc(offset, data, crc32)
                f.write(data)
                f.flush()
                if end - self._written_back >= WRITEBACK_BYTES:
                    # the disk writes while the next chunks arrive: the fsync before the
                    # file is placed then has little left (durable handoff 0.30 -> ~0.2 s
                    # finish for 300 MiB, scripts/bench.py handoff)
                    start_writeback(f.fileno(), self._written_back, end - self._written_back)
                    self._written_back = end
            except UploadCorrupted:
                self._reject()
                raise
            except OSError as err:
                self._reject()  # a partial that cannot grow only takes space: discard it
                if err.errno in _DISK_FULL_ERRNOS:
                    raise ResourceExhausted(
                        f"disk full on the server while receiving {self.header.name} "
                        f"({err.strerror}); upload discarded"
                    ) from err
                raise ServerError(
                    f"cannot write {self.header.name} on the server ({err.strerror}); "
                    "upload discarded"
                ) from err
            while len(self._hashing) > HASH_BACKLOG:
                self._hashing.popleft().result()
            self.offset = end

    def _update(self, data: bytes | memoryview) -> None:
        self._hasher.update(data)

    def _drain_hashing(self) -> None:
        """Waits for the pending sha256 updates (the digest is complete after this)."""
        while self._hashing:
            self._hashing.popleft().result()

    def commit(self, sha256: str = "", digest: str = "") -> HandoffResult:
        """Verifies and places the upload; ``sha256``: the digest sent with the last chunk
        (required when the header had none, else empty or equal to the header's); ``digest``:
        the one sent with the last chunk of a blake3 upload."""
        algorithm = self.header.algorithm
        sent = sha256 if algorithm == SHA256 else digest
        name, size, declared = self.header.name, self.header.size, self.header.sha256
        with self._slot.lock:
            self._own()
            self.close()  # also waits for the pending digest updates
            if self.offset != size:
                raise InvalidArgument(f"upload of {name} ended at byte {self.offset} of {size}")
            if sent and declared and sent != declared:
                raise InvalidArgument(
                    f"{name}: the last chunk's {algorithm} differs from the one in the header"
                )
            digest = declared or sent
            if not digest:
                raise InvalidArgument(
                    f"upload of {name} ended without the file's {algorithm} (in the header or "
                    "the last chunk)"
                )
            if not _SHA256_RE.fullmatch(digest):
                raise InvalidArgument(
                    f"{algorithm} must be 64 lowercase hex digits, got {digest[:80]!r}"
                )
            if self._hasher.hexdigest() != digest:
                self._service.storage.discard(self.key, size)
                raise UploadCorrupted(
                    f"{name}: {algorithm} of the received bytes differs from the declared "
                    "digest; upload discarded"
                )
            header = UploadHeader(name, digest, size, algorithm)
            return self._service._finish(
                header, self.key, self.project_uuid, self.received_bytes
            )

    def close(self) -> None:
        """Closes the partial file, keeping it for a later resume; ends the hash thread."""
        with self._slot.lock:
            if self._f is not None:
                self._f.close()
                self._f = None
            self._drain_hashing()
            self._hash_thread.shutdown(wait=True)
