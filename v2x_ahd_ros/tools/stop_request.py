"""A stop flag that a signal handler may set: the tools' Ctrl-C / SIGTERM path.

``threading.Event.set()`` takes the Event's lock. A Python signal handler runs in the main thread
between two bytecodes, possibly while that same thread is inside ``Event.wait()`` and holds that
lock; ``set()`` then blocks forever (test_stop_request.py provokes it: with an Event in its
place, its check failed 3 runs of 3). The window is a few bytecodes per poll, so it bites once
in many runs: the likely cause of the launcher still running 40 s after SIGINT in one CI run.
This flag is a plain attribute, so setting it takes no lock, and :meth:`StopRequest.wait` polls
with ``time.sleep``, which a signal interrupts.
"""

from __future__ import annotations

import signal
import time
from collections.abc import Iterable

__all__ = ["StopRequest"]


class StopRequest:
    """``set`` / ``is_set`` / ``wait`` like ``threading.Event``, safe from signal handlers."""

    def __init__(self, poll_s: float = 0.05) -> None:
        self.poll_s = float(poll_s)
        self._set = False
        self.signal_name: str | None = None

    def set(self) -> None:
        self._set = True      # one store: no lock, so a handler can never wait for its own thread

    def clear(self) -> None:
        self._set = False

    def is_set(self) -> bool:
        return self._set

    def wait(self, timeout: float) -> bool:
        """Sleep until set or ``timeout`` s have passed; True when set."""
        deadline = time.monotonic() + max(0.0, float(timeout))
        while not self._set:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            time.sleep(min(self.poll_s, left))
        return self._set

    def install(self, signals: Iterable[int] = (signal.SIGINT, signal.SIGTERM)) -> StopRequest:
        """Make each of ``signals`` set this flag (main thread only, as ``signal.signal``)."""
        for sig in signals:
            signal.signal(sig, self._handler)
        return self

    def _handler(self, signum: int, _frame: object) -> None:
        self.signal_name = signal.Signals(signum).name
        self._set = True
