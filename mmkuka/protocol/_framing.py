"""Framing: turn a received byte stream into records, split by EOS alternatives.

EthernetKRL's ``EOS="13,10|13|10"`` lists alternative end strings. :class:`LineBuffer`
keeps unconsumed bytes between feeds, remembers how far it has searched (so feeding
one byte at a time stays linear) and refuses to hold more than ``limit`` bytes without
a record end, as the robot's BUFFSIZE does.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterator, Sequence

from mmkuka._errors import RemoteProtocolError

__all__ = [
    "DEFAULT_EOS",
    "EOS_MAX_ALTERNATIVES",
    "EOS_MAX_CODES",
    "PADDING",
    "LineBuffer",
    "check_eos",
    "parse_eos",
]

DEFAULT_EOS: tuple[bytes, ...] = (b"\r\n", b"\r", b"\n")
# EKI 3.x can pad records with NULs; surrounding whitespace is not part of a record.
PADDING = b" \t\r\n\x00"
_PADDING = PADDING


EOS_MAX_ALTERNATIVES = 32
"""Most end strings one EOS attribute may list."""
EOS_MAX_CODES = 32
"""Most character codes (bytes) in one end string."""
_EOS_CODE = re.compile(r"[0-9]{1,3}")  # [0-9] is ASCII only, unlike \d or str.isdigit
_EOS_BLANKS = " \t\r\n"
_EOS_SHOW = 40


def _show_eos(text: str) -> str:
    return repr(text if len(text) <= _EOS_SHOW else text[:_EOS_SHOW] + "...")


def parse_eos(text: str) -> tuple[bytes, ...]:
    """Parse an EthernetKRL EOS attribute (``"13,10|13|10"``) into byte strings.

    ``|`` separates alternatives, ``,`` the decimal character codes of one; blanks
    around either are ignored. The rules: ASCII decimal digits only (no sign, no
    ``0x``, no other scripts' digits such as ``"١٣"``), each code 0..255, 1 to
    :data:`EOS_MAX_CODES` codes per alternative, at most :data:`EOS_MAX_ALTERNATIVES`
    alternatives. Alternatives are kept in the order given (duplicates too).

    Raises:
        ValueError: the text breaks a rule; the message quotes it (cut short) and
            names the alternative and the code at fault.
        TypeError: ``text`` is not a ``str``.
    """
    if not isinstance(text, str):
        raise TypeError(f"EOS must be a str, not {type(text).__name__}")
    shown = _show_eos(text)
    if not text.strip(_EOS_BLANKS):
        raise ValueError(f"EOS {shown} is empty; give decimal character codes, e.g. '13,10'")
    alternatives = text.split("|")
    if len(alternatives) > EOS_MAX_ALTERNATIVES:
        raise ValueError(
            f"EOS {shown} has {len(alternatives)} alternatives; at most {EOS_MAX_ALTERNATIVES}"
        )
    result: list[bytes] = []
    for number, alternative in enumerate(alternatives, start=1):
        if not alternative.strip(_EOS_BLANKS):
            raise ValueError(f"EOS {shown}: alternative {number} is empty")
        codes = alternative.split(",")
        if len(codes) > EOS_MAX_CODES:
            raise ValueError(
                f"EOS {shown}: alternative {number} has {len(codes)} codes; at most {EOS_MAX_CODES}"
            )
        values: list[int] = []
        for code in codes:
            code = code.strip(_EOS_BLANKS)
            if not _EOS_CODE.fullmatch(code) or int(code) > 255:
                raise ValueError(
                    f"EOS {shown}: {_show_eos(code)} in alternative {number} is not a "
                    "decimal character code 0..255"
                )
            values.append(int(code))
        result.append(bytes(values))
    return check_eos(tuple(result))


def check_eos(eos: tuple[bytes, ...]) -> tuple[bytes, ...]:
    """Check end strings given as bytes (the rules of :func:`parse_eos`).

    Raises:
        ValueError: no end string, more than :data:`EOS_MAX_ALTERNATIVES`, or one that
            is empty or longer than :data:`EOS_MAX_CODES` bytes.
        TypeError: not a tuple of bytes.
    """
    if not isinstance(eos, tuple) or not all(isinstance(end, bytes) for end in eos):
        raise TypeError(f"EOS must be a tuple of bytes, not {eos!r}"[:120])
    if not 1 <= len(eos) <= EOS_MAX_ALTERNATIVES:
        raise ValueError(f"EOS has {len(eos)} alternatives; 1..{EOS_MAX_ALTERNATIVES} allowed")
    for end in eos:
        if not 1 <= len(end) <= EOS_MAX_CODES:
            raise ValueError(f"EOS end string {end[:40]!r} must be 1..{EOS_MAX_CODES} bytes")
    return eos


_Search = Callable[[bytes | bytearray, int], "re.Match[bytes] | None"]
_PREPARED: dict[tuple[bytes, ...], tuple[_Search, int]] = {}


def _prepared_eos(eos: Sequence[bytes]) -> tuple[_Search, int]:
    """A search for the earliest end string (at one position the longest wins) and the
    longest end string's length.

    One compiled alternation, longest first: a regular expression takes the leftmost
    match and, there, the first alternative that matches — one C call per search
    instead of one ``find`` per alternative.
    """
    key = eos if type(eos) is tuple else tuple(eos)
    prepared = _PREPARED.get(key)
    if prepared is None:
        if not key or any(not e for e in key):
            raise ValueError("eos needs at least one non-empty end string")
        ordered = sorted(set(key), key=len, reverse=True)
        pattern = re.compile(b"|".join(re.escape(e) for e in ordered))
        prepared = (pattern.search, len(ordered[0]))
        if len(_PREPARED) < 64:  # a handful of distinct EOS sets in any real program
            _PREPARED[key] = prepared
    return prepared


class LineBuffer:
    """Accumulates received bytes and yields complete records with their raw bytes.

    Empty records (only whitespace/NUL between two end strings, as when a CR LF
    arrives split and CR alone is an alternative) are skipped, never yielded: their
    bytes lead the next record's raw bytes, so the raw parts of all records
    concatenated give back the stream.

    Args:
        eos: the end-string alternatives; at one position the longest wins.
        limit: most bytes held without a complete record; more raises
            :class:`~mmkuka.RemoteProtocolError`.
    """

    __slots__ = ("_buf", "_eof", "_lead", "_limit", "_max_eos", "_scan", "_search")

    def __init__(self, eos: Sequence[bytes] = DEFAULT_EOS, limit: int = 65534) -> None:
        # One buffer per connection: the end strings are prepared once per distinct set
        # (looked up here first: a buffer is made for every per-command connection).
        prepared = _PREPARED.get(eos) if type(eos) is tuple else None
        self._search, self._max_eos = prepared or _prepared_eos(eos)
        if limit < 1:
            raise ValueError(f"limit={limit!r} must be >= 1")
        self._limit = limit
        self._buf = bytearray()
        self._scan = 0
        # Bytes of skipped blank records: they lead the next record's raw bytes. Capped
        # at the limit (an endless run of bare end strings is not a record).
        self._lead = b""
        self._eof = False

    @property
    def pending(self) -> int:
        """Bytes held that are not yet part of a returned record."""
        return len(self._buf)

    @property
    def eof(self) -> bool:
        """True once :meth:`feed_eof` was called."""
        return self._eof

    def feed(self, data: bytes) -> None:
        """Add received bytes.

        Raises:
            RemoteProtocolError: more than ``limit`` bytes held without a record end
                (``raw``: the bytes held, which are dropped).
        """
        if self._eof:
            raise RemoteProtocolError(
                "data received after end of stream", raw=bytes(data), partial=True
            )
        self._buf += data
        if len(self._buf) > self._limit and self._find() is None:
            self._overflow(
                f"{len(self._buf)} bytes received without a record end "
                f"(BUFFSIZE limit {self._limit})"
            )

    def _overflow(self, message: str) -> None:
        raw = self._lead + bytes(self._buf)
        self.clear()
        raise RemoteProtocolError(message, raw=raw, partial=True)

    def feed_eof(self) -> None:
        """Note that the peer closed its side.

        Raises:
            RemoteProtocolError: the stream ended in the middle of a record (``raw``:
                the unterminated bytes, which are dropped).
        """
        self._eof = True
        if self._find() is None and self._buf.strip(_PADDING):
            raw = self._lead + bytes(self._buf)
            self.clear()
            raise RemoteProtocolError(
                f"connection closed in the middle of a record ({len(raw)} bytes unterminated)",
                raw=raw,
                partial=True,
            )

    def take_record(self, data: bytes) -> tuple[bytes, bytes] | None:
        """:meth:`feed` then :meth:`next_raw_record`, in one step.

        The usual case on a request/reply connection (nothing held, and ``data`` one
        whole record) is framed in ``data`` itself, with no copy through the buffer.

        Raises:
            RemoteProtocolError: as :meth:`feed` and :meth:`next_raw_record`.
        """
        if type(data) is bytes and not self._buf and not self._lead and not self._eof:
            found = self._search(data, 0)
            if found is not None:
                pos, end = found.span()
                if end == len(data) and pos <= self._limit:
                    record = data[:pos].strip(_PADDING)
                    if record:
                        return data, record
        self.feed(data)
        return self.next_raw_record()

    def next_record(self) -> bytes | None:
        """Return the next complete record (stripped), or ``None`` when more data is needed."""
        found = self.next_raw_record()
        return None if found is None else found[1]

    def next_raw_record(self) -> tuple[bytes, bytes] | None:
        """Return ``(raw, record)`` for the next complete record, or ``None``.

        ``raw`` is every byte consumed for it: skipped blank records before it, the
        record and its end string; ``record`` is stripped of padding.

        Raises:
            RemoteProtocolError: a record (or a tail without an end) over the limit.
        """
        buf = self._buf
        if not buf:  # the usual case before a reply arrives: nothing to scan
            return None
        while True:
            found = self._search(buf, self._scan)
            if found is None:
                self._scan = max(0, len(buf) - self._max_eos + 1)
                if len(buf) > self._limit:
                    # A tail left after earlier records is held to the same limit.
                    self._overflow(
                        f"{len(buf)} bytes received without a record end "
                        f"(BUFFSIZE limit {self._limit})"
                    )
                return None
            pos, end = found.span()
            if pos > self._limit:
                self._overflow(f"record of {pos} bytes exceeds the BUFFSIZE limit {self._limit}")
            if end == len(buf):  # the record is all that is held (the usual case): one copy
                raw = bytes(buf)
                buf.clear()
            else:
                raw = bytes(buf[:end])
                del buf[:end]
            record = raw[:pos].strip(_PADDING)
            self._scan = 0
            if record:
                if self._lead:
                    raw = self._lead + raw
                    self._lead = b""
                return raw, record
            self._lead = (self._lead + raw)[-self._limit :]

    def has_record(self) -> bool:
        """True if a complete, non-empty record is held (KUKA's receive flag)."""
        buf, pos = self._buf, 0
        while pos < len(buf):
            found = self._find_from(pos)
            if found is None:
                return False
            if bytes(buf[pos : found[0]]).strip(_PADDING):
                return True
            pos = found[0] + found[1]
        return False

    def clear(self) -> None:
        """Drop everything held."""
        self._buf.clear()
        self._scan = 0
        self._lead = b""

    def reset(self) -> None:
        """Drop everything held and forget the end of stream: as new."""
        self.clear()
        self._eof = False

    def held(self) -> bytes:
        """A copy of everything held (blank records before it included)."""
        return self._lead + bytes(self._buf)

    def take_rest(self) -> bytes:
        """Remove and return everything held (for a trace of an unfinished record)."""
        rest = self._lead + bytes(self._buf)
        self.clear()
        return rest

    def records(self) -> Iterator[bytes]:
        """Yield every complete record held now."""
        while (record := self.next_record()) is not None:
            yield record

    def _find_from(self, start: int) -> tuple[int, int] | None:
        found = self._search(self._buf, start)
        return None if found is None else (found.start(), found.end() - found.start())

    def _find(self) -> tuple[int, int] | None:
        buf = self._buf
        best = self._find_from(self._scan)
        if best is None:
            # An end string may be split across feeds: re-scan only its possible start.
            self._scan = max(0, len(buf) - self._max_eos + 1)
        return best
