"""v2x-ahd-relay: forward topics with extra delay and random loss (a degraded V2X link).

Each ``--map IN:OUT`` subscribes ``IN`` raw (serialized, nothing decoded) and republishes the
same bytes on ``OUT`` ``--delay-ms`` later, dropping each message with probability ``--loss``
(seeded, reproducible). The message type is taken from the graph (the first publisher of IN).
QoS on both sides: ``--reliable`` (keep last ``--depth``) or best effort. Used by the fault
injection tests: an encoder publishes on ``/<agent>/feature_tx``, the relay forwards to
``/<agent>/feature`` where the fusion node listens.

    python -m v2x_ahd_ros.tools.relay --map /cav_1/feature_tx:/cav_1/feature --delay-ms 300

On SIGINT / SIGTERM it prints, per topic, messages received, forwarded and dropped.
"""

from __future__ import annotations

import argparse
import heapq
import random
import sys
import threading
import time
from collections import Counter
from typing import Any

from v2x_ahd_ros.tools import configure_ros_environment
from v2x_ahd_ros.tools.stop_request import StopRequest

__all__ = ["Relay", "main"]


class Relay:
    """Delays and drops raw messages between topic pairs on ``node`` (see module docstring)."""

    def __init__(self, node: Any, pairs: list[tuple[str, str]], *, delay_s: float = 0.0,
                 loss: float = 0.0, seed: int = 0, reliable: bool = True,
                 depth: int = 10) -> None:
        if delay_s < 0:
            raise ValueError(f"delay {delay_s} s must be >= 0")
        if not 0.0 <= loss < 1.0:
            raise ValueError(f"loss {loss} must be in [0, 1)")
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

        self.node, self.pairs, self.delay_s, self.loss = node, pairs, delay_s, loss
        self.rng = random.Random(seed)
        self.qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                              reliability=(ReliabilityPolicy.RELIABLE if reliable
                                           else ReliabilityPolicy.BEST_EFFORT))
        self.received: Counter = Counter()
        self.forwarded: Counter = Counter()
        self.dropped: Counter = Counter()
        self._pubs: dict[str, Any] = {}
        self._queue: list[tuple[float, int, str, bytes]] = []     # (due, seq, out topic, raw)
        self._seq = 0
        self._lock = threading.Lock()
        node.create_timer(0.1, self._connect)
        node.create_timer(0.005, self._flush)

    def _connect(self) -> None:
        from v2x_ahd_ros.tools.play import message_class

        types = dict(self.node.get_topic_names_and_types())
        for src, dst in self.pairs:
            if dst in self._pubs or not types.get(src):
                continue
            cls = message_class(types[src][0])
            self._pubs[dst] = self.node.create_publisher(cls, dst, self.qos)
            self.node.create_subscription(cls, src, lambda raw, d=dst: self._on_msg(d, raw),
                                          self.qos, raw=True)

    def _on_msg(self, dst: str, raw: bytes) -> None:
        self.received[dst] += 1
        if self.loss and self.rng.random() < self.loss:
            self.dropped[dst] += 1
            return
        with self._lock:
            self._seq += 1
            heapq.heappush(self._queue, (time.monotonic() + self.delay_s, self._seq, dst, raw))
        if self.delay_s == 0:
            self._flush()

    def _flush(self) -> None:
        now = time.monotonic()
        while True:
            with self._lock:
                if not self._queue or self._queue[0][0] > now:
                    return
                _, _, dst, raw = heapq.heappop(self._queue)
            self._pubs[dst].publish(raw)
            self.forwarded[dst] += 1

    def table(self) -> str:
        lines = ["topic  received  forwarded  dropped"]
        lines += [f"{d}  {self.received[d]}  {self.forwarded[d]}  {self.dropped[d]}"
                  for _, d in self.pairs]
        return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="v2x-ahd-relay", description=__doc__.split("\n\n")[0])
    ap.add_argument("--map", action="append", required=True, metavar="IN:OUT",
                    help="forward topic IN to OUT (repeatable)")
    ap.add_argument("--delay-ms", type=float, default=0.0)
    ap.add_argument("--loss", type=float, default=0.0, metavar="P")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--best-effort", action="store_true", help="best-effort QoS (default reliable)")
    ap.add_argument("--depth", type=int, default=10)
    ap.add_argument("--domain-id", type=int, default=None)
    args = ap.parse_args(argv)
    pairs = []
    for m in args.map:
        src, sep, dst = m.partition(":")
        if not sep or not src.startswith("/") or not dst.startswith("/") or src == dst:
            ap.error(f"--map {m!r}: expected /in_topic:/out_topic (different topics)")
        pairs.append((src, dst))
    configure_ros_environment(args.domain_id)
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    stop = StopRequest().install()     # not threading.Event: see stop_request.py
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("v2x_ahd_relay")
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    try:
        relay = Relay(node, pairs, delay_s=args.delay_ms / 1e3, loss=args.loss, seed=args.seed,
                      reliable=not args.best_effort, depth=args.depth)
        print(f"relaying {pairs} delay {args.delay_ms:g} ms loss {args.loss:g}", flush=True)
        while not stop.is_set():
            ex.spin_once(timeout_sec=0.05)
        print(relay.table(), flush=True)
        return 0
    except ValueError as e:
        print(f"v2x-ahd-relay: {e}", file=sys.stderr)
        return 2
    finally:
        ex.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
