"""Episode records of a run in one compressed, append-only file.

A store file (``*.jsonl.gz``) is a sequence of gzip members; each member holds one or more
:class:`EpisodeRecord` as JSON lines (``EpisodeRecord.to_json()``, one record a line). Appending
adds a member at the end and flushes it to disk; nothing already written is touched, so a
finished record is never lost by a later write. A process killed while appending leaves a
truncated last member: reading drops that unreadable tail, and the next append cuts it off
before writing. :meth:`EpisodeStore.compact` rewrites a file as a single member (atomically:
a temporary file, then rename), which compresses several times better than one member per
record; a run compacts a file once every record it expects is in.

One process writes a store at a time: every append and compaction (and a run, for its whole
life: :meth:`EpisodeStore.writing`) holds an exclusive advisory lock (``flock``) on the file
``<store>.lock`` beside it, and a second writer is refused with :class:`StoreBusyError` rather
than cutting off or compacting away the first one's appends. Readers take no lock. Where
``fcntl`` is unavailable (Windows) writes go unlocked, and keeping to one writer is the user's
part.

``gzip.open`` and ``zcat`` read a compacted or appended file as one JSON-lines stream.
"""

from __future__ import annotations

import gzip
import os
import zlib
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from unveiler.core.records import EpisodeRecord, RecordError, write_bytes_atomic

try:
    import fcntl
except ImportError:  # Windows: no flock; writes go unlocked (see the module docstring)
    fcntl = None  # type: ignore[assignment]

STORE_SUFFIX = ".jsonl.gz"
"""The file name ending of an episode store."""

_GZIP_WBITS = 16 + zlib.MAX_WBITS  # zlib's window bits for one gzip member (header and CRC checked)
_FIRST_FEED = 1 << 14  # bytes a member's decompressor is fed first; doubled while the member goes on
LOCK_SUFFIX = ".lock"
"""Appended to a store's file name to name its writer lock file."""


class StoreBusyError(RuntimeError):
    """Another writer (another run, or another EpisodeStore object) holds a store's lock."""


@dataclass(frozen=True)
class StoreContents:
    """What a read of a store file found.

    Attributes:
        records: every record of the intact members, in file order.
        members: the number of intact gzip members.
        valid_bytes: the length of the intact prefix of the file (bytes).
        dropped_bytes: the length of the unreadable tail after it (an append that was cut
            off), 0 for an undamaged file.
    """

    records: tuple[EpisodeRecord, ...]
    members: int
    valid_bytes: int
    dropped_bytes: int
    rejected: tuple[RejectedLine, ...] = ()


@dataclass(frozen=True)
class RejectedLine:
    """A line of an intact member that is not a valid episode record (``scan(strict=False)``).

    Attributes:
        line: the line's bytes as stored (without its newline; they may not be UTF-8).
        reason: why it was rejected, naming the file, member, line and field.
    """

    line: bytes
    reason: str


def _parse_member(text: bytes, where: str, rejected: list[RejectedLine] | None) -> list[EpisodeRecord]:
    """The records of one intact member: JSON lines, UTF-8. A line that is not a record raises
    RecordError, or is added to ``rejected`` when that is a list."""
    records = []
    for number, line in enumerate(text.split(b"\n"), start=1):
        if not line.strip():
            continue
        try:
            records.append(EpisodeRecord.from_json(line.decode("utf-8")))
        except (RecordError, UnicodeDecodeError) as exc:
            reason = f"{where}, line {number}: {exc}"
            if rejected is None:
                raise RecordError(reason) from None
            rejected.append(RejectedLine(line, reason))
    return records


def _encode(records: Iterable[EpisodeRecord]) -> bytes:
    """One gzip member holding ``records`` as JSON lines; mtime 0 so equal records give equal bytes."""
    text = "".join(record.to_json() + "\n" for record in records)
    return gzip.compress(text.encode("utf-8"), compresslevel=9, mtime=0)


def _fsync_folder(folder: Path) -> None:
    """Make a new file's directory entry durable (a no-op where folders cannot be opened)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


class EpisodeStore:
    """One append-only file of episode records (see the module docstring).

    Only one writer at a time (a run's parent process: workers return their records to it), enforced
    by a lock (see the module docstring); any number may read. An ``EpisodeStore`` object
    remembers where the intact part of its file ends, so appends from the writing process do not
    re-read the file.

    Args:
        path: the store file, conventionally ending in ``.jsonl.gz``; created on first append.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self._end: int | None = None  # length of the intact file this object last read or wrote
        self._lock_fd: int | None = None  # the open, locked lock file while this object writes
        self._lock_depth = 0  # nested writing() blocks and single writes of this object

    def __repr__(self) -> str:
        return f"EpisodeStore({str(self.path)!r})"

    def exists(self) -> bool:
        return self.path.exists()

    @property
    def lock_path(self) -> Path:
        """The writer lock file, ``<store file name>.lock`` beside the store (there only while held)."""
        return self.path.with_name(self.path.name + LOCK_SUFFIX)

    @contextmanager
    def writing(self) -> Iterator[EpisodeStore]:
        """Hold the store's writer lock for the block (e.g. a whole run: scan, appends, compaction),
        so that no other writer changes the file between them. Appends and compactions inside it
        (of this object) reuse the lock; outside one each takes it for its own duration. Raises
        :class:`StoreBusyError` when another writer holds it."""
        self._acquire()
        try:
            yield self
        finally:
            self._release()

    def _acquire(self) -> None:
        self._lock_depth += 1
        if self._lock_depth > 1 or fcntl is None:
            return
        try:
            self.lock_path.parent.mkdir(parents=True, exist_ok=True)
            while True:
                fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o644)
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except BlockingIOError:
                    os.close(fd)
                    raise StoreBusyError(
                        f"episode store {self.path} is being written by another run (its lock {self.lock_path} is held); "
                        "wait for that run to finish, or write to another folder"
                    ) from None
                except BaseException:
                    os.close(fd)
                    raise
                # The last holder unlinks the lock file as it lets go: a lock taken on a file that is
                # no longer at lock_path guards nothing, so lock the one there now.
                try:
                    here = os.stat(self.lock_path)
                except FileNotFoundError:
                    here = None
                held = os.fstat(fd)
                if here is not None and (here.st_dev, here.st_ino) == (held.st_dev, held.st_ino):
                    self._lock_fd = fd
                    return
                os.close(fd)
        except BaseException:
            self._lock_depth -= 1
            raise

    def _release(self) -> None:
        self._lock_depth -= 1
        if self._lock_depth > 0 or self._lock_fd is None:
            return
        fd, self._lock_fd = self._lock_fd, None
        try:
            self.lock_path.unlink(missing_ok=True)  # while still locked, so that no one locks the old file meanwhile
        finally:
            os.close(fd)  # closing the last descriptor releases the lock

    @property
    def rejected_path(self) -> Path:
        """Where :meth:`set_aside` keeps lines taken out of the store: ``<name>.rejected.jsonl.gz``
        beside it (``sre+fcn.jsonl.gz`` -> ``sre+fcn.rejected.jsonl.gz``)."""
        stem = self.path.name[: -len(STORE_SUFFIX)] if self.path.name.endswith(STORE_SUFFIX) else self.path.name
        return self.path.with_name(f"{stem}.rejected{STORE_SUFFIX}")

    def scan(self, strict: bool = True) -> StoreContents:
        """Read the file: the records of its intact members, and where an unreadable tail (a cut
        off append) starts. A missing file is an empty store. When an intact member holds a line
        that is not an episode record (a wrong type, bytes that are not UTF-8, ...), ``strict``
        raises RecordError naming it; otherwise the line is returned in ``rejected``. A store
        that cannot be read (a folder at its path, no permission) raises RecordError either way."""
        try:
            data = self.path.read_bytes()
        except FileNotFoundError:
            return StoreContents((), 0, 0, 0)
        except OSError as exc:
            raise RecordError(f"cannot read episode store {self.path}: {exc}") from None
        rejected: list[RejectedLine] | None = None if strict else []
        records: list[EpisodeRecord] = []
        position, members = 0, 0
        view = memoryview(data)
        while position < len(data):
            # Fed in doubling slices of a view: the member's end is found without copying the rest
            # of the file (zlib copies what follows a member's end into unused_data), so a read
            # costs time linear in the file size whatever the number of members.
            member = zlib.decompressobj(_GZIP_WBITS)
            pieces: list[bytes] = []
            fed, feed = position, _FIRST_FEED
            try:
                while not member.eof and fed < len(data):
                    end = min(fed + feed, len(data))
                    pieces.append(member.decompress(view[fed:end]))
                    fed, feed = end, 2 * feed
            except zlib.error:
                break  # a damaged member: it and everything after it are the unreadable tail
            if not member.eof:
                break  # the member stops before its end: an append cut off by a kill
            members += 1
            records += _parse_member(b"".join(pieces), f"{self.path}, gzip member {members}", rejected)
            position = fed - len(member.unused_data)
        self._end = position
        return StoreContents(tuple(records), members, position, len(data) - position, tuple(rejected or ()))

    def read(self) -> list[EpisodeRecord]:
        """Every readable record, in the order they were appended (an unreadable tail is skipped)."""
        return list(self.scan().records)

    def index(self, key: Callable[[EpisodeRecord], Any]) -> dict[Any, EpisodeRecord]:
        """The readable records by ``key(record)``; of records with equal keys the last appended wins."""
        return {key(record): record for record in self.scan().records}

    def append(self, records: Sequence[EpisodeRecord]) -> None:
        """Add ``records`` as one gzip member at the end of the file and flush it to disk. An
        unreadable tail left by an interrupted append is cut off first; intact data is never
        rewritten."""
        if not records:
            return
        payload = _encode(records)
        with self.writing():
            end = self._end if self._end is not None and self._size() == self._end else self.scan(strict=False).valid_bytes
            self.path.parent.mkdir(parents=True, exist_ok=True)
            created = not self.path.exists()
            with open(self.path, "ab") as handle:
                if handle.tell() != end:
                    handle.truncate(end)  # drop the cut-off member; appends land after the intact data
                handle.write(payload)
                handle.flush()
                os.fsync(handle.fileno())
            if created:
                _fsync_folder(self.path.parent)
            self._end = end + len(payload)

    def compact(self, order: Callable[[EpisodeRecord], Any] | None = None) -> StoreContents:
        """Rewrite the file as one gzip member holding every readable record (none is dropped),
        sorted by ``order(record)`` (a stable sort; file order without it). The rewrite is atomic:
        a reader sees the old file or the new one. Returns what the new file holds."""
        with self.writing():
            records = list(self.scan().records)
            if not records and not self.path.exists():
                return StoreContents((), 0, 0, 0)
            if order is not None:
                records.sort(key=order)
            payload = _encode(records)
            write_bytes_atomic(self.path, payload)
            self._end = len(payload)
            return StoreContents(tuple(records), 1, len(payload), 0)

    def set_aside(self, lines: Sequence[bytes]) -> Path:
        """Append ``lines`` (stored lines, e.g. :attr:`RejectedLine.line` or a record's
        ``to_json()`` encoded) as one gzip member to :attr:`rejected_path` and flush it, before
        they are taken out of the store with :meth:`rewrite`. Returns that path."""
        path = self.rejected_path
        if lines:
            with self.writing():
                with open(path, "ab") as handle:
                    handle.write(gzip.compress(b"".join(line.rstrip(b"\n") + b"\n" for line in lines), compresslevel=9, mtime=0))
                    handle.flush()
                    os.fsync(handle.fileno())
        return path

    def rewrite(self, records: Sequence[EpisodeRecord]) -> StoreContents:
        """Replace the whole file by one gzip member holding exactly ``records`` (atomically):
        what a run does after :meth:`set_aside` moved invalid or mismatching lines out."""
        with self.writing():
            payload = _encode(records)
            write_bytes_atomic(self.path, payload)
            self._end = len(payload)
            return StoreContents(tuple(records), 1, len(payload), 0)

    def _size(self) -> int:
        try:
            return self.path.stat().st_size
        except FileNotFoundError:
            return 0
