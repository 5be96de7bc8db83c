"""Leak benchmark: the issue 6 item 2 workload at any size, with figures printed.

    PYTHONPATH=. python benchmarks/leaks.py                # 10,000 fast, 20 x each slow path
    PYTHONPATH=. python benchmarks/leaks.py 100000 50      # bigger

Fast calls cycle over the fault paths that fail (or succeed) at once: success, peer
closes before/mid reply, reset, garbage, wrong echo, non-integer status, extra and
missing fields, two replies in one segment, NUL padding, oversize, error status,
refused, and arguments refused before connecting. Slow paths wait for the deadline
(Time_Out 0.05 s): silent server, slow trickle, unterminated reply, connect timeout on
a full backlog, refused until the deadline. Everything runs on 127.0.0.1 only.

Exit status 1 if file descriptors or threads grew, or RSS grew by 8 MiB or more.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))  # shared helpers
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests" / "transport"))

from test_leaks import leak_run


def main(argv: list[str]) -> int:
    fast_calls = int(argv[0]) if argv else 10_000
    slow_each = int(argv[1]) if len(argv) > 1 else 20
    logging.getLogger("mmkuka").propagate = False
    figures = leak_run(fast_calls, slow_each)
    print(figures.report())
    grew = (
        figures.after.fds != figures.before.fds
        or figures.after.threads != figures.before.threads
        or figures.after.rss - figures.before.rss >= 8 * 2**20
    )
    return 1 if grew else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
