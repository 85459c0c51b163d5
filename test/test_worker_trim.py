"""The core worker's periodic malloc_trim: freed heap memory goes back to the OS.

The soak's rsu_0 encoder (98k-point clouds, half of them dropped as queue_overflow) grew its
resident memory by ~1.9 MB/min with glibc keeping the freed pages; these tests pin the
mechanism the node now uses against it (runtime/worker.py).
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np

from v2x_ahd_ros.runtime.worker import CoreWorker, release_free_memory


def _rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise AssertionError("no VmRSS")


def test_release_free_memory_returns_fragmented_pages_of_a_thread_arena() -> None:
    kept: list[np.ndarray] = []

    def fragment() -> None:
        # 64 KB buffers (below glibc's mmap threshold: heap, this thread's arena), every 10th
        # kept alive: the freed holes between them cannot be trimmed by free() alone.
        bufs = [np.ones(8192) for _ in range(1500)]
        kept.extend(bufs[::10])
        del bufs

    t = threading.Thread(target=fragment)
    t.start()
    t.join()
    before = _rss_mb()
    assert release_free_memory() is True          # glibc (Linux) has malloc_trim
    after = _rss_mb()
    assert before - after > 40.0, (before, after)  # ~86 MB freed of ~96 MB allocated
    assert len(kept) == 150 and float(kept[-1].sum()) == 8192.0


def test_worker_trims_on_its_period_only_when_enabled() -> None:
    polls: list[float] = []
    on = CoreWorker(lambda: polls.append(time.monotonic()), lambda r, m: None,
                    poll_period_s=0.01, trim_period_s=0.05)
    off = CoreWorker(lambda: None, lambda r, m: None, poll_period_s=0.01, trim_period_s=0.0)
    try:
        done = threading.Event()
        on.submit(done.set, cloud=True, what="cloud")
        assert done.wait(2.0)
        time.sleep(0.4)
        assert 3 <= on.trims <= 10, on.trims       # ~8 periods of 0.05 s in 0.4 s
        assert off.trims == 0
        assert polls                                # polling goes on beside the trims
    finally:
        on.stop()
        off.stop()
