"""Counting stop requests (SIGINT/SIGTERM) so that one request is never taken for two.

GNU ``timeout``, a shell's Ctrl-C and batch schedulers signal a whole process group, and
``timeout`` also signals its command directly: one request can reach a process twice, a few
microseconds apart (``timeout`` makes a system call between them), and when the process's
handler runs in between, the second looks like "send it again to stop at once".
Arrivals of a signal closer together than :data:`REPEAT_WINDOW_S` therefore count as one; a
person who means the second request sends it later than that.
"""

from __future__ import annotations

import time
from collections.abc import Callable

# Seconds within which a repeat of a stop signal is the same request delivered twice: far
# above a process group's delivery spread, far below a person's second Ctrl-C.
REPEAT_WINDOW_S = 1.0


class RequestTally:
    """Stop requests counted from signal arrivals: :meth:`arrive` at each, :attr:`count` so
    far. ``clock`` (seconds) is for tests."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self.count = 0
        self._clock = clock
        self._first: float | None = None
        self._last: float | None = None

    def arrive(self) -> bool:
        """Note a signal's arrival; True if it is a new request (then ``count`` grew), False
        if it came within :data:`REPEAT_WINDOW_S` of the last request counted."""
        now = self._clock()
        if self._last is not None and now - self._last < REPEAT_WINDOW_S:
            return False
        self._first = now if self._first is None else self._first
        self._last = now
        self.count += 1
        return True

    def since_first(self) -> float:
        """Seconds from the first request counted to the last."""
        return 0.0 if self._first is None else self._last - self._first
