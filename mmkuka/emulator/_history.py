"""The emulator's history file: one JSON line per closed task, durable before the reply.

``Emulator(history_file=PATH)`` / ``mmkuka emulator --history PATH`` keep the history
(every task the state machine closed: judged parts and aborted tasks, as
:attr:`Emulator.history <mmkuka.emulator.Emulator.history>` holds them) in a JSON Lines
file, so it survives a restart: 805 finds a part finished before it.

The scheme, and why:

* **Append, one ``os.write`` per record, then ``os.fsync``**, on a file descriptor
  opened with ``O_APPEND``. Each record is one complete line (``{...}\\n``) handed to
  the kernel in a single call; the reply to the request that closed the task (803,
  or the 801/800 that aborted one) is sent only after ``fsync`` returned, so a robot
  that got ``8102`` knows the part is on disk. Appending costs the same at the
  100,000th part as at the first; rewriting the whole file per part (write a
  temporary file, rename it) would cost O(history) per part.
* **What a crash can leave**: a process killed (``kill -9``) between two records
  leaves only complete lines. A kill during the one ``write`` of a large line, or a
  power cut before ``fsync``, can leave the *last* line cut (no line end). Loading
  ignores such a line with a log warning and cuts it off the file before appending,
  so the next record starts on a line of its own. Any other line that is not a
  record (in the middle, or a last line that does not start like a record) is an
  error naming the file and line, and the file is left untouched: it may not be
  ours (a trace log given by mistake).
* **max_history**: the in-memory history keeps the last ``max_history`` records; the
  file is *compacted* to exactly those (written to ``PATH.tmp``, fsynced, then
  renamed over ``PATH``: atomic) when the emulator starts with more than that in
  the file, and whenever the file reaches ``2 * max_history`` lines. So the file
  never holds more than ``2 * max_history`` lines and a restart restores exactly
  what the memory held.
* **One emulator per file**: the file is locked (``flock``, POSIX) while an emulator
  uses it; a second one refuses to start.
* :meth:`Emulator.reset <mmkuka.emulator.Emulator.reset>` empties the file with the
  memory.

A write that fails (disk full) is logged as an error and undone (the file is cut
back to its last complete line); the record stays in memory and the emulator keeps
serving.
"""

from __future__ import annotations

import collections
import contextlib
import errno
import json
import logging
import os
import stat
import sys
from collections.abc import Callable, Sequence

from mmkuka._errors import ConfigError
from mmkuka.emulator._state import PartRecord

if sys.platform != "win32":
    import fcntl

__all__ = ["HistoryFile", "record_line"]

log = logging.getLogger("mmkuka.emulator.history")

_WRITE_CHUNK = 1 << 20  # compaction writes the new file in pieces of this size


def record_line(record: PartRecord) -> bytes:
    """The history-file line of ``record``: compact ASCII JSON and a line end."""
    text = json.dumps(record.as_dict(), separators=(",", ":"), allow_nan=False)
    return text.encode("ascii") + b"\n"


def _write_all(fd: int, data: bytes) -> None:
    # One call for a record line; the loop only matters on a short write, which a
    # regular file gives only when the disk fills or a signal interrupts it.
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view) :]


def _lock(fd: int, path: str) -> None:
    if sys.platform == "win32":  # pragma: no cover - no flock there
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise OSError(
            errno.EBUSY, "history file in use by another emulator (locked)", path
        ) from None


class HistoryFile:
    """One emulator's history file (see the module docstring for the scheme).

    Args:
        path: the JSON Lines file; created at :meth:`open` if missing.
        max_history: the emulator's ``max_history`` (records kept).

    Not thread-safe by itself: the emulator calls it under its state lock.
    """

    def __init__(self, path: str | os.PathLike[str], max_history: int) -> None:
        if max_history < 1:
            raise ValueError(f"max_history={max_history!r} must be >= 1")
        self.path = os.fspath(path)
        self.max_history = max_history
        self._fd: int | None = None
        self._current: Callable[[], Sequence[PartRecord]] = list
        self._lines = 0  # record lines in the file
        self._good = 0  # bytes up to the end of the last complete record line
        self._cut = False  # the file ends with a cut line (dropped at open)
        self._tail_record = False  # ... which parsed whole, missing only its line end
        self._seen: tuple[int, int, int] | None = None  # (inode, size, mtime) when loaded

    def __repr__(self) -> str:
        state = "open" if self._fd is not None else "closed"
        return f"HistoryFile({self.path!r}, {self._lines} line(s), {state})"

    @property
    def lines(self) -> int:
        """Record lines in the file (as far as this object knows)."""
        return self._lines

    def _stat(self) -> tuple[int, int, int] | None:
        try:
            st = os.stat(self.path)
        except FileNotFoundError:
            return None
        return (st.st_ino, st.st_size, st.st_mtime_ns)

    def changed(self) -> bool:
        """True if the file is not as :meth:`load` left it (another process wrote it)."""
        return self._stat() != self._seen

    def load(self) -> list[PartRecord]:
        """Read the file: the last ``max_history`` records, oldest first.

        A missing file is an empty history. A cut last line is ignored (logged as a
        warning) and cut off at :meth:`open`.

        Raises:
            ConfigError: the file cannot be read, or a line other than a cut last
                line is not a history record (file and line named).
        """
        self._lines, self._good, self._cut, self._tail_record = 0, 0, False, False
        kept: collections.deque[PartRecord] = collections.deque(maxlen=self.max_history)
        try:
            st = os.stat(self.path)
        except FileNotFoundError:
            self._seen = None
            return []
        except OSError as exc:
            raise ConfigError(f"{self.path}: cannot read the history file: {exc}") from None
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(f"{self.path}: the history file is not a regular file")
        try:
            with open(self.path, "rb") as file:
                for number, line in enumerate(file, 1):
                    self._line(number, line, kept)
        except OSError as exc:
            raise ConfigError(f"{self.path}: cannot read the history file: {exc}") from None
        self._seen = (st.st_ino, st.st_size, st.st_mtime_ns)
        return list(kept)

    def _line(self, number: int, line: bytes, kept: collections.deque[PartRecord]) -> None:
        where = f"{self.path}:{number}"
        complete = line.endswith(b"\n")
        body = line.strip(b" \t\r\n")
        if complete and not body:  # a blank line is not a record; nothing to do
            self._good += len(line)
            return
        try:
            record = PartRecord.from_dict(json.loads(body))
        except (ValueError, RecursionError) as exc:  # JSONDecodeError is a ValueError
            if complete:
                raise ConfigError(f"{where}: not a history record: {exc}") from None
            # The last line, without a line end: what a kill or a power cut during
            # the write leaves (a record's start, or NULs). Anything else is not ours.
            if not (body.startswith(b"{") or not body.strip(b"\x00")):
                raise ConfigError(f"{where}: not a history record: {exc}") from None
            log.warning(
                "%s: the last line is cut (%d bytes, no line end: the emulator was "
                "stopped while writing it); ignored",
                where,
                len(line),
            )
            self._cut = True
            return
        kept.append(record)
        self._lines += 1
        if complete:
            self._good += len(line)
        else:  # a whole record that only lost its line end: keep it, add one at open
            self._tail_record = True
            self._good += len(line)

    def open(self, current: Callable[[], Sequence[PartRecord]]) -> None:
        """Open for appending (creating the file), lock it, repair or compact it.

        Args:
            current: returns the records in memory now (the ones :meth:`load`
                gave, once restored); compaction writes these.

        Raises:
            OSError: the file cannot be created, locked (another emulator uses it),
                repaired or compacted.
        """
        if self._fd is not None:
            raise RuntimeError(f"{self!r} is already open")
        self._current = current
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            _lock(fd, self.path)
            if self._cut:
                os.ftruncate(fd, self._good)
                log.warning("%s: cut last line removed", self.path)
            if self._tail_record:
                _write_all(fd, b"\n")
                self._good += 1
            os.fsync(fd)
        except BaseException:
            os.close(fd)
            raise
        self._fd = fd
        self._cut = self._tail_record = False
        if self._lines > self.max_history:
            self._compact()
        log.info("history file %s: %d record(s)", self.path, self._lines)

    def append(self, record: PartRecord) -> None:
        """Append ``record`` as one line and fsync; compact at ``2 * max_history``.

        A failure is logged and undone (never raised): the emulator keeps serving.
        """
        fd = self._fd
        if fd is None:
            log.error("history file %s is closed: record #%d not saved", self.path, record.number)
            return
        line = record_line(record)
        try:
            _write_all(fd, line)
            os.fsync(fd)
        except OSError as exc:
            log.error(
                "cannot write record #%d to the history file %s: %s; it is kept in memory only",
                record.number,
                self.path,
                exc,
            )
            try:  # cut a partly written line, so the next record starts cleanly
                os.ftruncate(fd, self._good)
            except OSError:
                log.exception("cannot cut the history file %s back", self.path)
            return
        self._good += len(line)
        self._lines += 1
        if self._lines >= 2 * self.max_history:
            self._compact()

    def clear(self) -> None:
        """Empty the file (``Emulator.reset``); logged, never raised, on failure."""
        try:
            if self._fd is not None:
                os.ftruncate(self._fd, 0)
                os.fsync(self._fd)
            elif os.path.isfile(self.path):
                os.truncate(self.path, 0)
        except OSError:
            log.exception("cannot empty the history file %s", self.path)
            return
        self._lines = self._good = 0
        self._cut = self._tail_record = False
        self._seen = self._stat()

    def close(self) -> None:
        """Close (and unlock) the file; idempotent."""
        fd, self._fd = self._fd, None
        if fd is not None:
            os.close(fd)
            self._seen = self._stat()

    def _compact(self) -> None:
        # Write the records in memory to PATH.tmp, fsync, lock it, rename it over PATH
        # (atomic: a reader or a crash sees the old file or the new one, never a mix),
        # fsync the directory so the rename itself is durable.
        assert self._fd is not None
        records = list(self._current())
        tmp = self.path + ".tmp"
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_TRUNC, 0o644)
        except OSError as exc:
            log.error("cannot compact the history file %s: %s", self.path, exc)
            return
        size = 0
        try:
            chunk: list[bytes] = []
            held = 0
            for record in records:
                line = record_line(record)
                chunk.append(line)
                held += len(line)
                size += len(line)
                if held >= _WRITE_CHUNK:
                    _write_all(fd, b"".join(chunk))
                    chunk, held = [], 0
            _write_all(fd, b"".join(chunk))
            os.fsync(fd)
            _lock(fd, tmp)
            os.replace(tmp, self.path)
        except OSError as exc:
            os.close(fd)
            log.error("cannot compact the history file %s: %s", self.path, exc)
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            return
        _fsync_dir(self.path)
        os.close(self._fd)
        self._fd = fd
        self._lines, self._good = len(records), size
        log.info("history file %s compacted to %d record(s)", self.path, len(records))


def _fsync_dir(path: str) -> None:
    if sys.platform == "win32":  # pragma: no cover - directories cannot be opened there
        return
    try:
        fd = os.open(os.path.dirname(os.path.abspath(path)), os.O_RDONLY)
    except OSError:
        return
    try:
        # Some file systems refuse fsync on a directory; the rename stands anyway.
        with contextlib.suppress(OSError):
            os.fsync(fd)
    finally:
        os.close(fd)
