"""v2x-ahd-play: publish a rosbag2 (mcap) bag's messages over DDS, as raw serialized CDR.

The bag is streamed (never loaded whole) and every message goes out as the bytes stored in the
bag: rosbags CDR and rclpy's serialization are interchangeable, so nothing is deserialized on the
way except the header stamp of the frame topic when a frame gate is used (the demo's lock-step).

Timing: message ``i`` is due at ``wall_start + (t_i - t_first) / rate``; ``rate 0`` publishes as
fast as possible. ``/clock`` carries the bag time of the message being published.

QoS: point clouds use sensor-data QoS (best effort, keep last 5) unless ``--reliable``;
``/agents`` and ``/tf_static`` are transient-local (latched) so late joiners still get them;
everything else is reliable, keep last 100.

Long runs and fault injection:

* ``--loop --restamp``: every loop after the first shifts header stamps (clouds, poses,
  detections, /tf transforms) and /clock by whole bag lengths, so time keeps running forward
  (a soak from a short bag); ``--loop`` alone makes the bag clock jump backwards at each loop.
* ``--loss P --seed N``: drop each message of a best-effort topic with probability P (the
  link's loss, reproducible); the drops are counted in the summary (``dropped``).
* ``--wait-for-subscribers S``: before playing, wait until every played topic has a subscriber
  (the first sweeps are otherwise lost to discovery).
"""

from __future__ import annotations

import argparse
import importlib
import signal
import struct
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from v2x_ahd_ros.convert.stamps import NS_PER_S, ns_to_stamp, set_stamp, stamp_to_ns
from v2x_ahd_ros.tools import configure_ros_environment
from v2x_ahd_ros.tools.stop_request import StopRequest

__all__ = ["BagMessages", "PlayStats", "Player", "header_stamp_ns", "message_class",
           "qos_for_topic", "main"]

TRANSIENT_LOCAL_TOPICS = frozenset({"/agents", "/tf_static"})
CLOCK_TOPIC = "/clock"
CLOUD_TYPE = "sensor_msgs/msg/PointCloud2"


def message_class(msgtype: str) -> type:
    """'pkg/msg/Name' -> the generated rclpy message class (``import pkg.msg``)."""
    parts = msgtype.split("/")
    if len(parts) != 3 or parts[1] != "msg":
        raise ValueError(f"message type {msgtype!r}: expected 'package/msg/Name'")
    pkg, _, name = parts
    try:
        module = importlib.import_module(f"{pkg}.msg")
    except ImportError as e:
        raise RuntimeError(f"message type {msgtype}: python module {pkg}.msg not importable "
                           f"({e}); is the interface package built into this venv?") from e
    try:
        return getattr(module, name)
    except AttributeError:
        raise RuntimeError(f"message type {msgtype}: {pkg}.msg has no {name}") from None


def qos_for_topic(topic: str, msgtype: str, *, reliable: bool = False) -> Any:
    """The publisher QoS profile for one bag topic (see the module docstring)."""
    from rclpy.qos import (
        DurabilityPolicy,
        HistoryPolicy,
        QoSProfile,
        ReliabilityPolicy,
        qos_profile_sensor_data,
    )

    if topic in TRANSIENT_LOCAL_TOPICS:
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                          reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.TRANSIENT_LOCAL)
    if msgtype == CLOUD_TYPE and not reliable:
        return qos_profile_sensor_data
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def header_stamp_ns(raw: bytes) -> int:
    """Stamp of a serialized message that starts with std_msgs/Header (sec int32, nanosec uint32).

    The 4-byte CDR encapsulation header says the byte order (0x01 in byte 1 = little endian).
    """
    if len(raw) < 12:
        raise ValueError(f"serialized message of {len(raw)} bytes is too short for a header stamp")
    endian = "<" if raw[1] & 0x01 else ">"
    sec, nsec = struct.unpack_from(endian + "iI", raw, 4)
    return sec * NS_PER_S + nsec


class BagMessages:
    """Raw, time-ordered message stream of a rosbag2 directory (rosbags reader, no typestore)."""

    def __init__(self, path: str | Path) -> None:
        from rosbags.rosbag2 import Reader

        self.path = Path(path)
        if not (self.path / "metadata.yaml").is_file():
            raise FileNotFoundError(f"{self.path}: not a rosbag2 directory (no metadata.yaml)")
        self._reader_cls = Reader
        with Reader(self.path) as reader:
            self.topics: dict[str, str] = {c.topic: c.msgtype for c in reader.connections}
            self.start_ns: int = reader.start_time
            self.end_ns: int = reader.end_time
            self.message_count: int = reader.message_count

    def iter(self, topics: Iterable[str] | None = None, start_ns: int | None = None,
             stop_ns: int | None = None) -> Iterator[tuple[str, str, int, bytes]]:
        """Yield (topic, msgtype, log time ns, raw CDR) in log-time order."""
        wanted = None if topics is None else set(topics)
        with self._reader_cls(self.path) as reader:
            conns = [c for c in reader.connections if wanted is None or c.topic in wanted]
            if not conns:
                return
            for conn, t, raw in reader.messages(connections=conns, start=start_ns, stop=stop_ns):
                yield conn.topic, conn.msgtype, t, bytes(raw)


# Types whose CDR starts with std_msgs/Header (stamp at byte 4): restamped in place.
HEADER_FIRST_TYPES = frozenset({
    "sensor_msgs/msg/PointCloud2", "geometry_msgs/msg/PoseStamped",
    "vision_msgs/msg/Detection3DArray", "v2x_ahd_msgs/msg/CooperativeFeature",
    "v2x_ahd_msgs/msg/AgentList", "std_msgs/msg/Header"})
TF_TYPE = "tf2_msgs/msg/TFMessage"


def shift_header_stamp(raw: bytes, offset_ns: int) -> bytes:
    """A serialized header-first message with its header stamp moved by ``offset_ns``."""
    stamp = header_stamp_ns(raw) + int(offset_ns)
    if stamp < 0:
        raise ValueError(f"shifted stamp {stamp} ns is negative")
    endian = "<" if raw[1] & 0x01 else ">"
    out = bytearray(raw)
    struct.pack_into(endian + "iI", out, 4, *ns_to_stamp(stamp))
    return bytes(out)


def _shift_tf(raw: bytes, offset_ns: int) -> bytes:
    from rclpy.serialization import deserialize_message, serialize_message

    cls = message_class(TF_TYPE)
    msg = deserialize_message(raw, cls)
    for t in msg.transforms:
        set_stamp(t.header.stamp, stamp_to_ns(t.header.stamp) + int(offset_ns))
    return serialize_message(msg)


@dataclass
class PlayStats:
    counts: Counter = field(default_factory=Counter)     # topic -> messages published
    dropped: Counter = field(default_factory=Counter)    # topic -> messages dropped (--loss)
    frames: int = 0                                      # frame-topic messages (gate calls)
    loops: int = 0
    wall_s: float = 0.0
    interrupted: bool = False

    def table(self) -> str:
        width = max([len(t) for t in self.counts] + [5])
        lines = [f"{'topic':<{width}}  messages"]
        lines += [f"{t:<{width}}  {n:8d}" for t, n in sorted(self.counts.items())]
        lines.append(f"{'total':<{width}}  {sum(self.counts.values()):8d}"
                     f"   ({self.loops} loop(s), {self.wall_s:.2f} s"
                     f"{', interrupted' if self.interrupted else ''})")
        if self.dropped:
            lines += [f"dropped (--loss) {t}: {n}" for t, n in sorted(self.dropped.items())]
        return "\n".join(lines)


class Player:
    """Publishes a bag on a given rclpy node; usable as a library (the demo does)."""

    def __init__(self, node: Any, bag: str | Path | BagMessages, *, rate: float = 1.0,
                 topics: Iterable[str] | None = None, clock: bool = False,
                 start_offset: float = 0.0, loop: bool = False, reliable: bool = False,
                 restamp: bool = False, loss: float = 0.0, seed: int = 0) -> None:
        if rate < 0:
            raise ValueError(f"rate {rate} must be >= 0 (0 = as fast as possible)")
        if not 0.0 <= loss < 1.0:
            raise ValueError(f"loss {loss} must be in [0, 1)")
        import random

        self.restamp = restamp
        self.loss = float(loss)
        self._rng = random.Random(seed)
        self._offset_ns = 0
        if start_offset < 0:
            raise ValueError(f"start offset {start_offset} s must be >= 0")
        self.node = node
        self.bag = bag if isinstance(bag, BagMessages) else BagMessages(bag)
        self.rate = float(rate)
        self.clock = clock
        self.loop = loop
        self.start_ns = self.bag.start_ns + int(round(start_offset * 1e9))
        if topics is not None:
            topics = list(topics)
            unknown = sorted(set(topics) - set(self.bag.topics))
            if unknown:
                raise ValueError(f"{self.bag.path}: topics not in the bag: {unknown}; "
                                 f"the bag has {sorted(self.bag.topics)}")
        self.topics = sorted(self.bag.topics) if topics is None else topics
        # Set by player.stop(), also from a signal handler: not a threading.Event (its set()
        # can deadlock the main thread waiting in it; see stop_request.py).
        self.stop_event = StopRequest()
        self.publishers: dict[str, Any] = {}
        self._lossy: set[str] = set()
        from rclpy.qos import ReliabilityPolicy

        for topic in self.topics:
            msgtype = self.bag.topics[topic]
            qos = qos_for_topic(topic, msgtype, reliable=reliable)
            self.publishers[topic] = node.create_publisher(message_class(msgtype), topic, qos)
            if qos.reliability == ReliabilityPolicy.BEST_EFFORT:
                self._lossy.add(topic)
        self._clock_pub = None
        if clock:
            from rclpy.qos import QoSProfile
            self._clock_pub = node.create_publisher(message_class("rosgraph_msgs/msg/Clock"),
                                                    CLOCK_TOPIC, QoSProfile(depth=10))

    def wait_for_subscribers(self, topics: Iterable[str] | None = None,
                             timeout: float = 10.0) -> dict[str, int]:
        """Wait until every topic (default: all played, and /clock) has a subscriber, or timeout.

        Returns the subscriber count per topic; the caller decides whether zero is an error.
        """
        pubs = dict(self.publishers)
        if self._clock_pub is not None:
            pubs[CLOCK_TOPIC] = self._clock_pub
        topics = list(pubs if topics is None else topics)
        deadline = time.monotonic() + timeout
        while True:
            counts = {t: pubs[t].get_subscription_count() for t in topics}
            if all(counts.values()) or time.monotonic() >= deadline or self.stop_event.is_set():
                return counts
            time.sleep(0.02)

    def stop(self) -> None:
        self.stop_event.set()

    def wait_for_acks(self, timeout: float = 2.0) -> bool:
        """Wait until reliable subscribers acknowledged everything (before the node goes away)."""
        from rclpy.duration import Duration

        deadline = time.monotonic() + timeout
        ok = True
        for pub in self.publishers.values():
            left = max(0.0, deadline - time.monotonic())
            ok &= pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9)))
        return ok

    def _publish_clock(self, t_ns: int) -> None:
        msg = message_class("rosgraph_msgs/msg/Clock")()
        set_stamp(msg.clock, int(t_ns))
        self._clock_pub.publish(msg)

    def play(self, *, frame_topic: str | None = None,
             after_frame: Callable[[int], None] | None = None,
             on_publish: Callable[[str, int, int, bytes], None] | None = None,
             frame_window_s: float = 0.05) -> PlayStats:
        """Publish the bag (looping if asked) until the end or :meth:`stop`.

        ``after_frame(stamp_ns)`` is called, with the header stamp of a ``frame_topic`` message,
        once every message logged up to ``frame_window_s`` after it is out (the rest of that
        sweep: other agents' clouds, poses; recorded bags log them a few ms apart). It may block
        (the demo waits there for the sweep's detections); the schedule restarts after it.
        ``on_publish(topic, bag_time_ns, wall_time_ns, raw)`` runs after every publish.
        """
        stats = PlayStats()
        t_begin = time.monotonic()
        # One bag length plus one typical message gap, so a restamped loop continues the rhythm.
        period = max(1, (self.bag.end_ns - self.bag.start_ns) // max(1, self.bag.message_count))
        span = self.bag.end_ns - self.start_ns + period
        while not self.stop_event.is_set():
            self._offset_ns = stats.loops * span if self.restamp else 0
            self._play_once(stats, frame_topic, after_frame, on_publish,
                            int(frame_window_s * 1e9))
            stats.loops += 1
            if not self.loop:
                break
        stats.interrupted = self.stop_event.is_set()
        stats.wall_s = time.monotonic() - t_begin
        return stats

    def _play_once(self, stats: PlayStats, frame_topic: str | None,
                   after_frame: Callable[[int], None] | None,
                   on_publish: Callable[[str, int, int, bytes], None] | None,
                   window_ns: int) -> None:
        # Latched topics recorded before the start offset still go out first.
        if self.start_ns > self.bag.start_ns:
            latched = [t for t in self.topics if t in TRANSIENT_LOCAL_TOPICS]
            last: dict[str, bytes] = {}
            for topic, _, _, raw in self.bag.iter(latched, stop_ns=self.start_ns):
                last[topic] = raw
            for topic, raw in last.items():
                self.publishers[topic].publish(self._stamped(topic, raw))
                stats.counts[topic] += 1
        ref_wall = time.monotonic()
        ref_bag: int | None = None
        group_t: int | None = None
        pending: int | None = None           # header stamp of the frame awaiting after_frame
        pending_until = 0                    # ... fired before the first message logged later
        for topic, _, t, raw in self.bag.iter(self.topics, start_ns=self.start_ns):
            if self.stop_event.is_set():
                return
            if pending is not None and (t > pending_until or topic == frame_topic):
                after_frame(pending)
                pending = None
                ref_wall, ref_bag = time.monotonic(), t   # waiting must not make us "late"
            if ref_bag is None:
                ref_bag = t
            if self.rate > 0:
                delay = ref_wall + (t - ref_bag) / 1e9 / self.rate - time.monotonic()
                if delay > 0 and self.stop_event.wait(delay):
                    return
            if self._clock_pub is not None and t != group_t:
                self._publish_clock(t + self._offset_ns)
            group_t = t
            if self.loss and topic in self._lossy and self._rng.random() < self.loss:
                stats.dropped[topic] += 1
                continue
            raw = self._stamped(topic, raw)
            self.publishers[topic].publish(raw)
            stats.counts[topic] += 1
            if on_publish is not None:
                on_publish(topic, t, time.time_ns(), raw)
            if topic == frame_topic and after_frame is not None:
                stats.frames += 1
                pending, pending_until = header_stamp_ns(raw), t + window_ns
        if pending is not None and not self.stop_event.is_set():
            after_frame(pending)


    def _stamped(self, topic: str, raw: bytes) -> bytes:
        """``raw`` with its stamps moved by the current loop offset (``restamp``)."""
        if not self._offset_ns:
            return raw
        msgtype = self.bag.topics[topic]
        if msgtype in HEADER_FIRST_TYPES:
            return shift_header_stamp(raw, self._offset_ns)
        if msgtype == TF_TYPE:
            return _shift_tf(raw, self._offset_ns)
        return raw


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="v2x-ahd-play", description=__doc__.split("\n\n")[0])
    p.add_argument("bag", type=Path, help="rosbag2 directory (mcap storage)")
    p.add_argument("--rate", type=float, default=1.0,
                   help="playback speed factor; 0 = as fast as possible (default 1)")
    p.add_argument("--loop", action="store_true", help="replay until interrupted")
    p.add_argument("--topics", nargs="+", metavar="TOPIC", help="play only these topics")
    p.add_argument("--clock", action="store_true", help="publish bag time on /clock")
    p.add_argument("--start-offset", type=float, default=0.0, metavar="S",
                   help="skip the first S seconds of the bag (latched topics still go out)")
    p.add_argument("--reliable", action="store_true",
                   help="publish point clouds RELIABLE instead of sensor-data best effort")
    p.add_argument("--wait-for-subscribers", type=float, default=0.0, metavar="S",
                   help="before playing, wait up to S s until every topic has a subscriber")
    p.add_argument("--restamp", action="store_true",
                   help="with --loop: shift stamps by the bag length each loop (time runs on)")
    p.add_argument("--loss", type=float, default=0.0, metavar="P",
                   help="drop each best-effort message with probability P (fault injection)")
    p.add_argument("--seed", type=int, default=0, help="random seed of --loss")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds of playing (with --loop)")
    p.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (default: env)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    configure_ros_environment(args.domain_id)
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    try:
        bag = BagMessages(args.bag)
    except (FileNotFoundError, OSError, ValueError) as e:
        print(f"v2x-ahd-play: {e}", file=sys.stderr)
        return 2
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("v2x_ahd_player")
    try:
        try:
            player = Player(node, bag, rate=args.rate, topics=args.topics, clock=args.clock,
                            start_offset=args.start_offset, loop=args.loop,
                            reliable=args.reliable, restamp=args.restamp, loss=args.loss,
                            seed=args.seed)
        except (ValueError, RuntimeError) as e:
            print(f"v2x-ahd-play: {e}", file=sys.stderr)
            return 2
        # Ctrl-C / SIGTERM stop between two messages; the summary is still printed.
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: player.stop())
        print(f"playing {bag.path} ({bag.message_count} messages, "
              f"{(bag.end_ns - bag.start_ns) / 1e9:.1f} s, rate {args.rate:g})", flush=True)
        if args.wait_for_subscribers > 0:
            counts = player.wait_for_subscribers(timeout=args.wait_for_subscribers)
            missing = [t for t, n in counts.items() if n == 0]
            if missing:
                print(f"no subscriber after {args.wait_for_subscribers:g} s on: "
                      f"{', '.join(missing)}", flush=True)
        if args.duration is not None:
            timer = threading.Timer(args.duration, player.stop)
            timer.daemon = True
            timer.start()
        stats = player.play()
        if not stats.interrupted:
            player.wait_for_acks(1.0)   # let the last reliable samples leave before the node goes
        print(stats.table(), flush=True)
        return 0
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
