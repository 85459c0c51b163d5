"""Drop counters by reason, throttled warnings and latency statistics (plain Python, no ROS).

Nodes turn :meth:`Diagnostics.status` into a ``diagnostic_msgs/DiagnosticStatus``; the counters are
the visible record of every input a node refused (tests read them from /diagnostics).
"""

from __future__ import annotations

import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = ["Diagnostics", "LatencyStats", "ThrottledLog"]

OK, WARN, ERROR = 0, 1, 2   # diagnostic_msgs/DiagnosticStatus levels


class ThrottledLog:
    """At most one message per ``key`` every ``period_s``; suppressed ones are counted."""

    def __init__(self, sink: Callable[[str], None], period_s: float = 2.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self._sink, self._period, self._clock = sink, period_s, clock
        self._last: dict[str, float] = {}
        self._suppressed: Counter[str] = Counter()

    def __call__(self, key: str, message: str) -> bool:
        """Emit ``message`` unless ``key`` was emitted within the period; True when emitted."""
        now = self._clock()
        last = self._last.get(key)
        if last is not None and now - last < self._period:
            self._suppressed[key] += 1
            return False
        n = self._suppressed.pop(key, 0)
        self._last[key] = now
        self._sink(message + (f" (+{n} similar suppressed)" if n else ""))
        return True


class LatencyStats:
    """Rolling window of durations (ms) with p50/p95/mean/max."""

    def __init__(self, window: int = 200) -> None:
        self._v: deque[float] = deque(maxlen=window)
        self.count = 0

    def add(self, ms: float) -> None:
        self._v.append(float(ms))
        self.count += 1

    def summary(self) -> dict[str, float]:
        if not self._v:
            return {"n": 0}
        a = np.fromiter(self._v, float)
        return {"n": self.count, "p50": float(np.percentile(a, 50)),
                "p95": float(np.percentile(a, 95)), "mean": float(a.mean()), "max": float(a.max())}


@dataclass
class StatusDict:
    name: str
    level: int
    message: str
    hardware_id: str
    values: dict[str, str]


class Diagnostics:
    """Counters of dropped inputs by reason + named counters + latency series for one node."""

    def __init__(self, name: str, warn: Callable[[str], None], period_s: float = 2.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.name = name
        self.drops: Counter[str] = Counter()
        self.counts: Counter[str] = Counter()
        self.latency: dict[str, LatencyStats] = {}
        self.log = ThrottledLog(warn, period_s, clock)

    def drop(self, reason: str, message: str) -> None:
        """Count a refused input under ``reason`` and warn (throttled per reason)."""
        self.drops[reason] += 1
        self.log(reason, f"dropped ({reason}): {message}")

    def note(self, reason: str, message: str) -> None:
        """Count an input that was accepted but altered (e.g. subsampled) and warn, throttled."""
        self.counts[reason] += 1
        self.log(reason, message)

    def count(self, key: str, n: int = 1) -> None:
        self.counts[key] += n

    def time(self, key: str, ms: float) -> None:
        self.latency.setdefault(key, LatencyStats()).add(ms)

    def status(self, hardware_id: str = "") -> StatusDict:
        """A DiagnosticStatus-shaped summary: WARN while any input was dropped, else OK."""
        values = {f"drop/{k}": str(v) for k, v in sorted(self.drops.items())}
        values.update({f"count/{k}": str(v) for k, v in sorted(self.counts.items())})
        for k, s in sorted(self.latency.items()):
            for sk, sv in s.summary().items():
                values[f"{k}/{sk}"] = f"{sv:.3f}" if isinstance(sv, float) else str(sv)
        total = sum(self.drops.values())
        msg = "ok" if not total else "dropped " + ", ".join(
            f"{k}={v}" for k, v in sorted(self.drops.items()))
        return StatusDict(self.name, WARN if total else OK, msg, hardware_id, values)
