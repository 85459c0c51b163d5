"""StopRequest: the tools' signal-safe stop flag (see v2x_ahd_ros/tools/stop_request.py)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

from v2x_ahd_ros.tools.stop_request import StopRequest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_wait_times_out_false_and_returns_true_soon_after_set_from_another_thread() -> None:
    stop = StopRequest(poll_s=0.01)
    t0 = time.monotonic()
    assert stop.wait(0.1) is False
    assert time.monotonic() - t0 >= 0.1
    threading.Timer(0.1, stop.set).start()
    t0 = time.monotonic()
    assert stop.wait(5.0) is True
    assert time.monotonic() - t0 < 1.0
    stop.clear()
    assert not stop.is_set()


# The launcher's supervise loop, with a far tighter poll so that signals land inside wait()
# thousands of times. With threading.Event in its place the handler's set() blocks on the lock
# its own thread holds in Event.wait, and the child never exits (what hung the launcher in CI).
_CHILD = textwrap.dedent("""
    import os, signal, sys, time
    sys.path.insert(0, sys.argv[1])
    from v2x_ahd_ros.tools.stop_request import StopRequest
    stop = StopRequest(poll_s=1e-5).install((signal.SIGUSR1,))
    print("ready", flush=True)
    seen, t_end = 0, time.monotonic() + 3.0
    while time.monotonic() < t_end:
        if stop.wait(1e-5):
            stop.clear()
            seen += 1
    print(seen, stop.signal_name, flush=True)
""")


def test_signals_landing_inside_wait_never_deadlock_the_waiting_thread() -> None:
    proc = subprocess.Popen([sys.executable, "-c", _CHILD, REPO], stdout=subprocess.PIPE,
                            text=True)
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == "ready"
        sent = 0
        while proc.poll() is None and sent < 4000:
            os.kill(proc.pid, signal.SIGUSR1)
            sent += 1
            time.sleep(0.0005)
        out, _ = proc.communicate(timeout=20)
    finally:
        proc.kill()
    assert proc.returncode == 0, out
    seen, name = out.split()
    assert name == "SIGUSR1"
    assert int(seen) > 100, out          # the handler really ran while the loop waited
