"""Hand-written trace files for the tests of ``profile learn`` and the replay.

Records in the proxy's form (:func:`mmkuka._trace.make_record`), with a fixed time
and the robot at 10.0.0.5 (port 50000 + the connection id), so that what a test
expects of them is exact.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from mmkuka._trace import make_record

TS = "2026-01-01T00:00:00.000000+00:00"

Exchange = tuple[bytes, bytes | None]
"""``(request raw, reply raw or None)``."""


def rec(conn: int, direction: str, raw: bytes = b"", *, source: str = "proxy",
        **extra: Any) -> dict[str, Any]:  # fmt: skip
    """One record; ``extra`` keys replace or add to the format's."""
    record = make_record(source=source, conn=conn, peer=f"10.0.0.5:{50000 + conn}",
                         direction=direction, raw=raw, ts=TS)  # fmt: skip
    record.update(extra)
    return record


def connection(
    conn: int, exchanges: Sequence[Exchange], *, close: bool = True
) -> list[dict[str, Any]]:
    """One connection: open, each request and its reply (if any), close."""
    rows = [rec(conn, "open")]
    for request, reply in exchanges:
        rows.append(rec(conn, "request", request))
        if reply is not None:
            rows.append(rec(conn, "reply", reply))
    if close:
        rows.append(rec(conn, "close"))
    return rows


def per_command(exchanges: Sequence[Exchange], first: int = 1) -> list[dict[str, Any]]:
    """KUKA style: one connection per exchange, ids from ``first``."""
    rows: list[dict[str, Any]] = []
    for n, exchange in enumerate(exchanges, start=first):
        rows += connection(n, [exchange])
    return rows


def write_trace(path: Path, rows: Sequence[dict[str, Any] | str]) -> Path:
    """Write records (dicts) and raw lines (str, e.g. junk) one per line; returns ``path``."""
    path.write_text("".join((r if isinstance(r, str) else json.dumps(r)) + "\n" for r in rows))
    return path
