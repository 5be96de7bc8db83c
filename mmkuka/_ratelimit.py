"""Rate-limited logging of one repeated event, such as a connection refused at a limit.

A flood of connections must not become a flood of log lines: each line is written
synchronously by whatever thread logs it (the emulator's event loop, the proxy's accept
thread), and a stderr on a pipe nobody reads blocks that thread once the pipe is full.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

__all__ = ["RateLimitedLog"]


class RateLimitedLog:
    """Log the first of a run of events in full, then at most one summary per period.

    The first event is logged with its own message. Events in the ``period`` seconds
    after the last line are only counted; when the period ends a single summary is
    logged, ``"<N> more <what> in the last <T> s"`` (by a timer thread, or by the next
    event if the timer is late, or by :meth:`close`). After a quiet period the next
    event is logged in full again.

    Thread-safe. An event costs a lock and a clock read, plus one log call when a line
    is due; at most one timer thread exists at a time.

    Args:
        logger: where the lines go.
        what: the summary's noun phrase, e.g. ``"connection(s) refused at the limit"``.
        period: seconds between lines during a run of events (> 0).
        level: the logging level of every line.
        clock: a monotonic clock in seconds (tests may pass their own).
    """

    def __init__(
        self,
        logger: logging.Logger,
        what: str,
        *,
        period: float = 10.0,
        level: int = logging.WARNING,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not period > 0:
            raise ValueError(f"period={period!r} must be > 0 seconds")
        self.logger = logger
        self.what = what
        self.period = period
        self.level = level
        self._clock = clock
        self._lock = threading.Lock()
        self._since: float | None = None  # when the last line was logged (None: quiet)
        self._count = 0  # events counted since then
        self._timer: threading.Timer | None = None
        self._closed = False

    def event(self, msg: str, *args: object) -> None:
        """One occurrence; ``msg % args`` is logged if it opens a run, else counted."""
        summary: tuple[int, float] | None = None
        with self._lock:
            now = self._clock()
            since = self._since
            if since is None or (self._count == 0 and now - since >= self.period):
                self._since, self._count = now, 0
                full = True
            else:
                full = False
                self._count += 1
                if now - since >= self.period:
                    summary = self._take(now)
                elif self._timer is None and not self._closed:
                    self._start_timer(since + self.period - now)
        if full:
            self.logger.log(self.level, msg, *args)
        elif summary is not None:
            self._log_summary(summary)

    def close(self) -> None:
        """Log what is still counted and stop the timer; later events log without one."""
        with self._lock:
            self._closed = True
            timer, self._timer = self._timer, None
            summary = self._take(self._clock()) if self._count else None
        if timer is not None:
            timer.cancel()
            if timer is not threading.current_thread():
                timer.join(1.0)  # bounded: leak checks count threads
        if summary is not None:
            self._log_summary(summary)

    def _take(self, now: float) -> tuple[int, float]:
        # Caller holds the lock. The summary starts a new period at ``now``.
        assert self._since is not None
        taken = (self._count, now - self._since)
        self._since, self._count = now, 0
        return taken

    def _start_timer(self, delay: float) -> None:
        timer = threading.Timer(max(0.0, delay), self._on_timer)
        timer.name = "mmkuka-ratelimit"
        timer.daemon = True
        self._timer = timer
        timer.start()

    def _on_timer(self) -> None:
        with self._lock:
            if self._timer is not threading.current_thread():
                return  # cancelled, or replaced by close()
            self._timer = None
            summary = self._take(self._clock()) if self._count else None
        if summary is not None:
            self._log_summary(summary)

    def _log_summary(self, summary: tuple[int, float]) -> None:
        count, seconds = summary
        self.logger.log(self.level, "%d more %s in the last %.1f s", count, self.what, seconds)
