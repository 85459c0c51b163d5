"""run_node's exit status around shutdown, in a subprocess with its own rclpy default context.

rclpy shuts the context down from its signal thread, so a stop that lands while the executor
builds its wait set raises RCLError instead of ExternalShutdownException (seen once in CI as a
fusion node exiting 1 after SIGINT). The race is narrow: each trial below stops a busy node
at a different moment, and on this VM about one trial in twenty hit it before the fix.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

from v2x_ahd_ros.nodes.testing import ros_test_env

SCRIPT = textwrap.dedent("""
    import json, random, sys, threading
    import rclpy
    from rclpy.node import Node
    from v2x_ahd_ros.nodes import run_node

    random.seed(7)
    trials, codes, raised = int(sys.argv[1]), [], []

    def stopped_busy():        # a timer firing as fast as it can; shutdown from another thread
        node = Node("busy")
        node.create_timer(0.0, lambda: None)
        threading.Timer(random.uniform(0.01, 0.05), rclpy.shutdown).start()
        return node

    for _ in range(trials):
        try:
            codes.append(run_node(stopped_busy, []))
        except Exception as exc:      # the bug: an orderly stop reported as a crash
            raised.append(repr(exc))

    def failing():             # a real failure while the context is up must not be swallowed
        node = Node("failing")
        def boom():
            raise RuntimeError("callback failed")
        node.create_timer(0.01, boom)
        return node

    try:
        run_node(failing, [])
        real = "returned"
    except RuntimeError as exc:
        real = str(exc)

    def unbuildable():
        raise ValueError("no checkpoint")

    print(json.dumps({"codes": codes, "raised": raised, "real": real,
                      "unbuildable": run_node(unbuildable, [])}))
""")


def test_shutdown_racing_the_executor_is_an_orderly_stop_and_real_errors_still_raise():
    trials = 120
    env = ros_test_env(100 + (os.getpid() * 7 + 97) % 100)
    out = subprocess.run([sys.executable, "-c", SCRIPT, str(trials)], capture_output=True,
                         text=True, timeout=180, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["raised"] == [], got["raised"][:3]
    assert got["codes"] == [0] * trials
    assert got["real"] == "callback failed"
    assert got["unbuildable"] == 2 and "cannot start: no checkpoint" in out.stderr
