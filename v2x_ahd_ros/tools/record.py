"""v2x-ahd-record: record topics into a rosbag2 (mcap) bag from raw serialized messages.

Topics and their types are discovered from the ROS graph (a named topic is subscribed as soon as a
publisher of it appears). Messages are taken serialized (``raw=True``) and written as they are
through :class:`v2x_ahd_ros.bag.writer.ScenarioWriter.write_raw`, at their receive time (as
rosbag2 does). The subscriber QoS follows the publishers': reliable only if every publisher is,
transient-local only if every publisher is (so a latched ``/agents`` is still received).

Ctrl-C / SIGTERM: stop discovering, take every message already delivered (drain), close the
bag (metadata.yaml written, mcap summary flushed), print the counts.

Crash safety: the pending MCAP chunk is closed and handed to the OS at least every
``--flush-period`` seconds (0.5 by default), on a message or from a timer when none comes, so a
recorder killed with SIGKILL loses at most that much; ``v2x-ahd-bag-repair BAG`` then rebuilds
the summary, footer and metadata.yaml. Only topics that were recorded become channels, each with
the QoS profiles its publishers offered (rosbag2's ``offered_qos_profiles``).
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable
from functools import partial
from pathlib import Path
from typing import Any

from v2x_ahd_ros.convert.stamps import NS_PER_S
from v2x_ahd_ros.tools import configure_ros_environment
from v2x_ahd_ros.tools.stop_request import StopRequest

__all__ = ["DEFAULT_EXCLUDE", "Recorder", "ensure_msgtype", "main", "offered_qos",
           "qos_matching_publishers"]

log = logging.getLogger(__name__)

# Per-node housekeeping topics; --all skips them (name them explicitly to record them).
DEFAULT_EXCLUDE = frozenset({"/rosout", "/parameter_events"})


def _msg_search_dirs() -> list[Path]:
    prefixes = [sys.prefix] + [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(":") if p]
    return [Path(p) / "share" for p in dict.fromkeys(prefixes)]


def ensure_msgtype(typestore: Any, msgtype: str) -> None:
    """Register ``msgtype`` (and its nested types) from installed .msg files if the typestore
    lacks it, so the bag carries a correct schema for any type seen on the graph."""
    from rosbags.typesys import get_types_from_msg

    pending: dict[str, Any] = {}          # parsed but not yet registered, dependencies first
    todo = [msgtype]
    while todo:
        name = todo.pop()
        if name in typestore.fielddefs or name in pending:
            continue
        pkg, _, short = name.split("/")
        path = next((d / pkg / "msg" / f"{short}.msg" for d in _msg_search_dirs()
                     if (d / pkg / "msg" / f"{short}.msg").is_file()), None)
        if path is None:
            raise KeyError(f"message type {name}: not in the typestore and no {pkg}/msg/"
                           f"{short}.msg under {[str(d) for d in _msg_search_dirs()]}")
        types = get_types_from_msg(path.read_text(), name)
        pending.update(types)
        todo.extend(sub for _, desc in types[name][1] for sub in _nested_names(desc))
    if pending:
        typestore.register(pending)


def _nested_names(desc: Any) -> Iterable[str]:
    # rosbags field descriptors: (NODETYPE, payload); NAME nodes carry the nested type name,
    # sequences/arrays wrap another descriptor.
    kind, payload = desc
    if getattr(kind, "name", "") == "NAME":
        yield payload
    elif isinstance(payload, tuple) and payload and isinstance(payload[0], tuple):
        yield from _nested_names(payload[0])


def qos_matching_publishers(node: Any, topic: str, depth: int = 1000) -> Any:
    """Subscriber QoS that matches every current publisher of ``topic`` (None: no publisher).

    Reliable only if all publishers are (a reliable reader does not match a best-effort
    writer); transient-local only if all are (so latched samples are received).
    """
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    infos = node.get_publishers_info_by_topic(topic)
    if not infos:
        return None
    reliable = all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in infos)
    latched = all(i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for i in infos)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


def _rosbags_qos(profile: Any) -> Any:
    """An rclpy QoSProfile -> rosbags ``Qos`` (the enums share rmw's numeric values)."""
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )

    def t(d: Any) -> Any:
        ns = int(d.nanoseconds)
        return QosTime(sec=ns // NS_PER_S, nsec=ns % NS_PER_S)

    def enum(cls: Any, value: Any) -> Any:
        try:
            return cls(int(value))
        except ValueError:
            return cls.UNKNOWN

    return Qos(history=enum(QosHistory, profile.history), depth=int(profile.depth),
               reliability=enum(QosReliability, profile.reliability),
               durability=enum(QosDurability, profile.durability),
               deadline=t(profile.deadline), lifespan=t(profile.lifespan),
               liveliness=enum(QosLiveliness, profile.liveliness),
               liveliness_lease_duration=t(profile.liveliness_lease_duration),
               avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions))


def offered_qos(node: Any, topic: str) -> list[Any]:
    """rosbags ``Qos`` of every current publisher of ``topic`` (what rosbag2 stores)."""
    return [_rosbags_qos(i.qos_profile) for i in node.get_publishers_info_by_topic(topic)]


class Recorder:
    """Records raw messages of ``topics`` (None = all but DEFAULT_EXCLUDE) seen by ``node``.

    The node must be spun by the caller (the CLI spins it; the demo spins it in a thread).
    ``on_message(topic, raw, info)`` runs after each message is written (info = rclpy message
    info: source/received timestamps).
    """

    def __init__(self, node: Any, out: str | Path, topics: Iterable[str] | None = None, *,
                 exclude: Iterable[str] = DEFAULT_EXCLUDE, typestore: Any = None,
                 on_message: Callable[[str, bytes, dict], None] | None = None,
                 discovery_period: float = 0.1, verbose: bool = False,
                 flush_period_s: float = 0.5) -> None:
        from v2x_ahd_ros.bag.layout import get_typestore
        from v2x_ahd_ros.bag.writer import ScenarioWriter

        self.node = node
        self.out = Path(out)
        self.topics = None if topics is None else set(topics)
        self.exclude = set(exclude)
        self.typestore = typestore if typestore is not None else get_typestore()
        self.on_message = on_message
        self.verbose = verbose
        self.counts: Counter = Counter()
        self.types: dict[str, str] = {}
        self._subs: dict[str, Any] = {}
        self._qos: dict[str, list[Any]] = {}
        self._skipped: set[str] = set()
        self._lock = threading.Lock()
        self._closed = False
        # No agent list of its own: a recording only holds what it heard.
        self.writer = ScenarioWriter(self.out, [], self.typestore, write_tf=False,
                                     layout_channels=False, flush_period_s=flush_period_s).open()
        self._timer = node.create_timer(discovery_period, self.discover)
        # Quiet topics: a timer flushes too (a write flushes when one is due).
        self._flush_timer = node.create_timer(min(flush_period_s, 0.25), self._flush_if_due)
        self.discover()

    def discover(self) -> None:
        """Subscribe to every wanted topic that has a publisher and is not subscribed yet."""
        if self._closed:
            return
        for name, types in self.node.get_topic_names_and_types():
            if name in self._subs or name in self._skipped:
                continue
            if self.topics is not None and name not in self.topics:
                continue
            if self.topics is None and name in self.exclude:
                continue
            qos = self._qos_for(name)
            if qos is None:       # only subscribers so far: wait for a publisher
                continue
            if len(types) != 1:
                self._skip(name, f"has several types {types}")
                continue
            try:
                ensure_msgtype(self.typestore, types[0])
                from v2x_ahd_ros.tools.play import message_class
                cls = message_class(types[0])
            except (KeyError, RuntimeError, ValueError) as e:
                self._skip(name, str(e))
                continue
            self.types[name] = types[0]
            self._qos[name] = offered_qos(self.node, name)
            self._subs[name] = self.node.create_subscription(
                cls, name, partial(self._on_msg, name, types[0]), qos, raw=True)
            if self.verbose:
                print(f"recording {name} [{types[0]}]", flush=True)

    def stop_discovery(self) -> None:
        """No new subscriptions from now on (at shutdown: a topic appearing during the drain
        would otherwise start a fresh, partial recording)."""
        self._timer.cancel()

    def matched(self, topic: str) -> int:
        """Publishers matched by our subscription of ``topic`` (0 when not subscribed yet)."""
        sub = self._subs.get(topic)
        return 0 if sub is None else sub.get_publisher_count()

    def _skip(self, topic: str, why: str) -> None:
        self._skipped.add(topic)
        self.node.get_logger().warning(f"not recording {topic}: {why}")

    def _qos_for(self, topic: str) -> Any:
        return qos_matching_publishers(self.node, topic)

    def _on_msg(self, topic: str, msgtype: str, raw: bytes, info: dict) -> None:
        with self._lock:
            if self._closed:
                return
            self.writer.write_raw(topic, msgtype, int(info["received_timestamp"]), raw,
                                  offered_qos=self._qos.get(topic, ()))
            self.counts[topic] += 1
        if self.on_message is not None:
            self.on_message(topic, raw, info)

    def _flush_if_due(self) -> None:
        with self._lock:
            if not self._closed and self.writer.flush_due():
                self.writer.flush()

    def drain(self, executor: Any, quiet_s: float = 0.3, max_s: float = 5.0) -> None:
        """Take what DDS already delivered: spin until no message came for ``quiet_s``."""
        deadline = time.monotonic() + max_s
        last, quiet_since = sum(self.counts.values()), time.monotonic()
        while time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
            now_total = sum(self.counts.values())
            if now_total != last:
                last, quiet_since = now_total, time.monotonic()
            elif time.monotonic() - quiet_since >= quiet_s:
                break

    def close(self) -> None:
        """Stop recording and close the bag (idempotent)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._timer.cancel()
            self._flush_timer.cancel()
            for sub in self._subs.values():
                self.node.destroy_subscription(sub)
            self.writer.close()

    def table(self) -> str:
        """Messages recorded per topic, plus the total and the output path."""
        width = max([len(t) for t in self.types] + [5])
        lines = [f"{'topic':<{width}}  messages"]
        lines += [f"{t:<{width}}  {self.counts[t]:8d}" for t in sorted(self.types)]
        lines.append(f"{'total':<{width}}  {sum(self.counts.values()):8d}   -> {self.out}")
        return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="v2x-ahd-record", description=__doc__.split("\n\n")[0])
    p.add_argument("-o", "--output", type=Path, required=True,
                   help="output bag directory (must not exist)")
    p.add_argument("topics", nargs="*", metavar="TOPIC", help="topics to record")
    p.add_argument("-a", "--all", action="store_true",
                   help=f"record every topic except {sorted(DEFAULT_EXCLUDE)}")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds")
    p.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (default: env)")
    p.add_argument("--flush-period", type=float, default=0.5, metavar="S",
                   help="close the pending chunk at least every S seconds (crash safety)")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if bool(args.topics) == bool(args.all):
        parser.error("give either TOPIC... or --all")
    if args.output.exists():
        parser.error(f"{args.output} already exists")
    configure_ros_environment(args.domain_id)
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    stop = StopRequest().install()     # not threading.Event: see stop_request.py
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("v2x_ahd_recorder")
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    recorder = None
    try:
        if not args.flush_period > 0:
            parser.error(f"--flush-period must be positive, got {args.flush_period}")
        recorder = Recorder(node, args.output, None if args.all else args.topics, verbose=True,
                            flush_period_s=args.flush_period)
        print(f"recording to {args.output} (Ctrl-C to stop)", flush=True)
        t_end = None if args.duration is None else time.monotonic() + args.duration
        while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
            executor.spin_once(timeout_sec=0.1)
        recorder.stop_discovery()
        recorder.drain(executor)
        recorder.close()
        print(recorder.table(), flush=True)
        missing = sorted(set(args.topics) - set(recorder.types)) if args.topics else []
        if missing:
            print(f"never seen (no publisher): {', '.join(missing)}", flush=True)
        return 0
    finally:
        if recorder is not None:
            recorder.close()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
