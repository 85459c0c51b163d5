"""One worker thread that owns a node's core object (plain Python threading, no ROS).

Why: with one executor thread, a cloud subscription is not served while the model runs, so a
flood of bad messages fills the middleware's history and pushes good sweeps out unseen. The
node's callbacks therefore only take, check and convert messages and :meth:`CoreWorker.submit`
the core call; the worker runs those calls one at a time, in arrival order (a pose before the
cloud that needs it, as before), plus ``poll`` every ``poll_period_s``. Only clouds are bounded
(``max_clouds`` waiting): when full, the oldest waiting cloud is dropped and counted
(``queue_overflow``), so the newest sweep is always the one kept. Everything else (poses) is
bounded by ``max_items``. ``idle`` (optional) runs whenever the queue has been emptied: the
fusion node fuses its due frames there, after it has taken every waiting message.

Every ``trim_period_s`` (0: never) the worker asks glibc to hand freed memory back to the OS
(``malloc_trim(0)``, also inside the worker thread's own arena). Why: the clouds (MB each, a
different size every sweep) are allocated on the executor thread and freed on either thread;
glibc then keeps the freed pages of both arenas, and a node fed faster than it encodes (most
clouds dropped as ``queue_overflow``) grew its resident memory steadily in the soak.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import threading
import time
from collections import deque
from collections.abc import Callable

__all__ = ["CoreWorker", "release_free_memory"]


@functools.lru_cache(maxsize=1)
def _malloc_trim() -> Callable[[int], int] | None:
    name = ctypes.util.find_library("c")
    try:
        fn = ctypes.CDLL(name).malloc_trim if name else None
    except (OSError, AttributeError):     # not glibc (musl, macOS): nothing to trim
        return None
    if fn is not None:
        fn.argtypes, fn.restype = [ctypes.c_size_t], ctypes.c_int
    return fn


def release_free_memory() -> bool:
    """glibc ``malloc_trim(0)``: return free heap pages of every arena to the OS.

    False where the C library has no ``malloc_trim``.
    """
    fn = _malloc_trim()
    if fn is None:
        return False
    fn(0)
    return True


class CoreWorker:
    """Serial executor of core calls on a daemon thread (see the module docstring)."""

    def __init__(self, poll: Callable[[], None], drop: Callable[[str, str], None], *,
                 poll_period_s: float = 0.05, max_clouds: int = 4, max_items: int = 1024,
                 trim_period_s: float = 0.0, idle: Callable[[], None] | None = None,
                 name: str = "core worker") -> None:
        self._poll, self._drop, self._idle = poll, drop, idle
        self._period = float(poll_period_s)
        self._trim_period = float(trim_period_s)
        self.trims = 0
        self._max_clouds, self._max_items = int(max_clouds), int(max_items)
        self._q: deque[tuple[bool, str, Callable[[], None]]] = deque()
        self._clouds = 0
        self._cv = threading.Condition()
        self._stop = False
        self.busy = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    @property
    def queued_clouds(self) -> int:
        return self._clouds

    @property
    def queued(self) -> int:
        """Items waiting (clouds and the rest)."""
        return len(self._q)

    def submit(self, fn: Callable[[], None], *, cloud: bool = False, what: str = "") -> None:
        """Queue ``fn`` (a core call and its publishing); ``cloud`` items are bounded."""
        with self._cv:
            if cloud and self._clouds >= self._max_clouds:
                for i, (is_cloud, old, _) in enumerate(self._q):
                    if is_cloud:
                        del self._q[i]
                        self._clouds -= 1
                        self._drop("queue_overflow", f"{old} dropped: {self._max_clouds} newer "
                                                     "clouds wait for the model")
                        break
            elif len(self._q) >= self._max_items:
                self._drop("queue_overflow", f"{what} dropped: {self._max_items} items queued")
                return
            self._q.append((cloud, what, fn))
            self._clouds += int(cloud)
            self._cv.notify()

    def stop(self, timeout: float = 5.0) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify()
        self._thread.join(timeout)

    def _run(self) -> None:
        next_poll = time.monotonic() + self._period
        next_trim = time.monotonic() + self._trim_period
        while True:
            with self._cv:
                while not self._q and not self._stop:
                    left = next_poll - time.monotonic()
                    if left <= 0:
                        break
                    self._cv.wait(left)
                if self._stop:
                    return
                item = self._q.popleft() if self._q else None
                if item is not None:
                    self._clouds -= int(item[0])
                self.busy = item is not None
            try:
                if item is not None:
                    item[2]()
                if time.monotonic() >= next_poll:
                    next_poll = time.monotonic() + self._period
                    self._poll()
                if self._idle is not None and not self._q:
                    self._idle()
                if self._trim_period > 0 and time.monotonic() >= next_trim:
                    next_trim = time.monotonic() + self._trim_period
                    if release_free_memory():
                        self.trims += 1
            except Exception as exc:  # noqa: BLE001 - the worker must survive any single input
                self._drop("internal_error", f"{item[1] if item else 'poll'}: "
                                             f"{type(exc).__name__}: {exc}")
            finally:
                self.busy = False
