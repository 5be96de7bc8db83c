"""Leak-check helpers shared by the sync and the asyncio leak tests: the fast fault
scripts a run cycles through, and the process's file descriptors, threads and RSS."""

from __future__ import annotations

import gc
import os
import threading
from typing import Any

import attrs
import psutil
from scripted_server import Close, ReadLine, Reset, Send, reply

FAST_SCRIPTS: list[list[Any]] = [
    reply(b"803,8102,1,0,0,0\r\n"),                       # success
    [ReadLine(), Close()],                                 # closes before replying
    [ReadLine(), Send(b"803,81"), Close()],                # closes mid-line
    [ReadLine(), Reset()],                                 # resets
    [Close()],                                             # closes before reading
    reply(b"\xff\xfe\x00garbage\r\n"),                     # binary garbage
    reply(b"802,8101\r\n"),                                # wrong echo
    reply(b"803,OK\r\n"),                                  # non-integer status
    reply(b"803,8102,1,0,0,0,9\r\n"),                      # extra fields
    reply(b"803,8102,1\r\n"),                              # missing fields
    reply(b"803,8102,1,0,0,0\r\n803,8005\r\n"),            # two replies in one segment
    reply(b"\x00\x00803,8102,0,1,2,3\x00\r\n\x00"),        # NUL padding
    [ReadLine(), Send(b"8" * 100), Close()],               # oversize (BUFFSIZE 64)
    reply(b"803,8005\r\n"),                                # error status
]  # fmt: skip
SLOW_PATHS = ("silent", "trickle", "unterminated", "connect timeout", "refused until deadline")


@attrs.frozen
class Usage:
    fds: int
    threads: int
    os_threads: int
    rss: int

    def __str__(self) -> str:
        return (
            f"fds {self.fds}, threads {self.threads} (OS {self.os_threads}), "
            f"RSS {self.rss / 2**20:.1f} MiB"
        )


def usage() -> Usage:
    gc.collect()
    process = psutil.Process()
    return Usage(
        len(os.listdir("/proc/self/fd")),
        threading.active_count(),
        process.num_threads(),
        process.memory_info().rss,
    )
