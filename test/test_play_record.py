"""v2x-ahd-play / v2x-ahd-record over real DDS, in separate processes.

A small scenario bag written with ScenarioWriter is played and recorded; the recording is read
back and compared message by message (the bytes must be identical: both tools pass the CDR
through untouched). The recorder is stopped with SIGINT / SIGTERM right after the last message
was acknowledged, so the test also proves it takes what DDS already delivered before closing.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from v2x_ahd_ros.bag.layout import AgentInfo
from v2x_ahd_ros.bag.writer import ScenarioWriter
from v2x_ahd_ros.tools import ros_environment

REPO = Path(__file__).resolve().parents[1]
N_FRAMES = 8
STEP_NS = 100_000_000
T0_NS = 1_700_000_000_000_000_000


def _domain(offset: int) -> int:
    # One domain per test and per pytest process: parallel runs on the machine stay apart.
    return 120 + (os.getpid() * 7 + offset) % 100


def _env(domain: int) -> dict[str, str]:
    env = ros_environment(domain_id=domain, for_child=True)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env["PYTHONUNBUFFERED"] = "1"
    return env


def _tool(name: str, *args: str, env: dict[str, str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", f"v2x_ahd_ros.tools.{name}", *args],
                            env=env, cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def _finish(proc: subprocess.Popen, timeout: float = 30.0) -> tuple[int, str]:
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
        raise AssertionError(f"process did not finish in {timeout} s; output:\n{out}") from None
    return proc.returncode, out


def _read(bag: Path) -> dict[str, list[tuple[int, bytes]]]:
    from rosbags.rosbag2 import Reader

    out: dict[str, list[tuple[int, bytes]]] = {}
    with Reader(bag) as r:
        for conn, t, raw in r.messages():
            out.setdefault(conn.topic, []).append((t, bytes(raw)))
    return out


def _cdr_equal(sent: list[bytes], got: list[bytes]) -> bool:
    """Same messages, same order; DDS may append up to 3 zero bytes of CDR alignment padding
    at the end of a payload (the encapsulation header is unchanged), nothing else may differ."""
    return len(sent) == len(got) and all(
        g[:len(s)] == s and len(g) - len(s) < 4 and not any(g[len(s):])
        for s, g in zip(sent, got, strict=True))


def _types(bag: Path) -> dict[str, str]:
    from rosbags.rosbag2 import Reader

    with Reader(bag) as r:
        return {c.topic: c.msgtype for c in r.connections}


@pytest.fixture
def small_bag(tmp_path: Path) -> Path:
    rng = np.random.default_rng(3)
    agents = [AgentInfo("cav_0"), AgentInfo("rsu_0", agent_type=1, sensor_height=5.0)]
    path = tmp_path / "small"
    with ScenarioWriter(path, agents) as w:
        w.write_agents()
        for i in range(N_FRAMES):
            t = T0_NS + i * STEP_NS
            for k, a in enumerate(agents):
                T = np.eye(4)
                T[:3, 3] = (i * 1.0, 3.0 * k, a.sensor_height)
                pts = rng.uniform(-20, 20, (300 + 10 * i, 4)).astype(np.float32)
                pts[:, 3] = rng.uniform(0, 1, len(pts))
                w.write_sweep(a.name, t, pts, T)
            w.write_ground_truth(t, np.array([[5.0 + i, 1.0, -1.0, 4.2, 1.8, 1.5, 0.2]]),
                                 [7], ["car"])
    return path


def test_play_record_round_trip_is_identical(small_bag: Path, tmp_path: Path) -> None:
    env = _env(_domain(0))
    out = tmp_path / "rec"
    rec = _tool("record", "-o", str(out), "--all", env=env)
    try:
        play = _tool("play", str(small_bag), "--rate", "10", "--reliable",
                     "--wait-for-subscribers", "20", env=env)
        rc, play_out = _finish(play, 60)
        assert rc == 0, play_out
        assert "no subscriber" not in play_out, play_out
        time.sleep(0.5)
    finally:
        rec.send_signal(signal.SIGINT)
    rc, rec_out = _finish(rec)
    assert rc == 0, rec_out

    src, got = _read(small_bag), _read(out)
    assert set(got) == set(src), (sorted(src), sorted(got), rec_out)
    for topic, msgs in src.items():
        assert _cdr_equal([raw for _, raw in msgs], [raw for _, raw in got[topic]]), topic
    assert _types(out) == _types(small_bag)
    # The player's summary counts what it sent; the recorder's what it wrote.
    total = sum(len(v) for v in src.values())
    assert re.search(rf"/cav_0/lidar/points\s+{N_FRAMES}\n", play_out), play_out
    assert re.search(rf"total\s+{total}\b", play_out), play_out
    assert re.search(rf"total\s+{total}\b", rec_out), rec_out


def test_play_topics_offset_clock(small_bag: Path, tmp_path: Path) -> None:
    env = _env(_domain(1))
    out = tmp_path / "rec"
    topics = ["/cav_0/lidar/points", "/agents"]
    rec = _tool("record", "-o", str(out), *topics, "/clock", "/rsu_0/lidar/points", env=env)
    try:
        play = _tool("play", str(small_bag), "--rate", "0", "--reliable", "--clock",
                     "--topics", *topics, "--start-offset", "0.25",
                     "--wait-for-subscribers", "20", env=env)
        rc, play_out = _finish(play, 60)
        assert rc == 0, play_out
        time.sleep(0.5)
    finally:
        rec.send_signal(signal.SIGINT)
    rc, rec_out = _finish(rec)
    assert rc == 0, rec_out

    src, got = _read(small_bag), _read(out)
    start = min(t for msgs in src.values() for t, _ in msgs) + 250_000_000
    want = [raw for t, raw in src["/cav_0/lidar/points"] if t >= start]
    assert 0 < len(want) < N_FRAMES
    assert _cdr_equal(want, [raw for _, raw in got["/cav_0/lidar/points"]])
    # /agents is latched and recorded before the offset: it still goes out, once.
    assert _cdr_equal([raw for _, raw in src["/agents"]], [raw for _, raw in got["/agents"]])
    assert "/rsu_0/lidar/points" not in got            # filtered out by --topics
    assert "never seen (no publisher): /rsu_0/lidar/points" in rec_out
    # /clock: one tick per distinct bag time played, carrying that bag time.
    from v2x_ahd_ros.bag.layout import get_typestore

    ts = get_typestore()
    ticks = [ts.deserialize_cdr(raw, "rosgraph_msgs/msg/Clock").clock for _, raw in got["/clock"]]
    ticks_ns = [c.sec * 1_000_000_000 + c.nanosec for c in ticks]
    assert ticks_ns == [t for t, _ in src["/cav_0/lidar/points"] if t >= start]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_record_stop_signal_loses_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                          sig: signal.Signals) -> None:
    import rclpy
    from rclpy.context import Context
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rclpy.signals import SignalHandlerOptions
    from std_msgs.msg import String

    domain = _domain(2 + int(sig))
    env = _env(domain)
    for key in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "FASTRTPS_DEFAULT_PROFILES_FILE",
                "RMW_IMPLEMENTATION"):
        if key in env:
            monkeypatch.setenv(key, env[key])
    out = tmp_path / "rec"
    rec = _tool("record", "-o", str(out), "/chatter", env=env)
    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("chatter_pub", context=ctx)
    n = 300
    try:
        pub = node.create_publisher(String, "/chatter", QoSProfile(
            depth=1000, reliability=ReliabilityPolicy.RELIABLE))
        deadline = time.monotonic() + 20
        while pub.get_subscription_count() == 0:
            assert time.monotonic() < deadline, "recorder never subscribed"
            assert rec.poll() is None, _finish(rec)[1]
            time.sleep(0.05)
        pad = "x" * 100_000
        for i in range(n):
            pub.publish(String(data=f"message {i:04d} {pad}"))
        # Signal at once: most messages are still in flight or untaken (without the drain only
        # a handful of the 300 reach the bag); the recorder must take them all before closing.
        rec.send_signal(sig)
        rc, rec_out = _finish(rec)
    finally:
        node.destroy_node()
        rclpy.shutdown(context=ctx)
    assert rc == 0, rec_out
    got = _read(out)["/chatter"]
    from v2x_ahd_ros.bag.layout import get_typestore

    ts = get_typestore()
    assert [ts.deserialize_cdr(raw, "std_msgs/msg/String").data[:12] for _, raw in got] == [
        f"message {i:04d}" for i in range(n)]
    assert all(a[0] <= b[0] for a, b in zip(got, got[1:], strict=False))   # receive times
    # The mcap file is complete (summary + CRCs): the mcap library reads it independently.
    from mcap.reader import make_reader

    with open(next(out.glob("*.mcap")), "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count == n


def test_player_qos_and_stamp_helpers() -> None:
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    from v2x_ahd_ros.tools.play import header_stamp_ns, message_class, qos_for_topic

    cloud = qos_for_topic("/cav_0/lidar/points", "sensor_msgs/msg/PointCloud2")
    assert cloud.reliability == ReliabilityPolicy.BEST_EFFORT
    latched = qos_for_topic("/agents", "v2x_ahd_msgs/msg/AgentList")
    assert latched.durability == DurabilityPolicy.TRANSIENT_LOCAL
    assert latched.reliability == ReliabilityPolicy.RELIABLE
    assert qos_for_topic("/cav_0/lidar/points", "sensor_msgs/msg/PointCloud2",
                         reliable=True).reliability == ReliabilityPolicy.RELIABLE
    from rclpy.serialization import serialize_message
    from std_msgs.msg import Header

    h = Header()
    h.stamp.sec, h.stamp.nanosec = 1_700_000_001, 250
    assert header_stamp_ns(serialize_message(h)) == 1_700_000_001_000_000_250
    assert message_class("std_msgs/msg/Header") is Header
    with pytest.raises(RuntimeError, match="nope_msgs.msg not importable"):
        message_class("nope_msgs/msg/Thing")
    with pytest.raises(ValueError, match="package/msg/Name"):
        message_class("std_msgs/Header")


def test_player_frame_gate_in_process(small_bag: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """after_frame fires once per ego sweep, after the whole sweep is out and before the next."""
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    from v2x_ahd_ros.tools.play import Player

    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    ctx = Context()
    rclpy.init(context=ctx, domain_id=_domain(9), signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("gate_test", context=ctx)
    try:
        player = Player(node, small_bag, rate=0)
        poses_out = {"/rsu_0/pose": 0, "/cav_0/pose": 0}      # published so far
        gates: list[tuple[int, int, int]] = []

        def on_publish(topic: str, _t: int, _wall: int, _raw: bytes) -> None:
            if topic in poses_out:
                poses_out[topic] += 1

        def after_frame(stamp: int) -> None:
            gates.append((stamp, poses_out["/cav_0/pose"], poses_out["/rsu_0/pose"]))

        stats = player.play(frame_topic="/cav_0/lidar/points", after_frame=after_frame,
                            on_publish=on_publish)
    finally:
        node.destroy_node()
        rclpy.shutdown(context=ctx)
    assert [g[0] for g in gates] == [T0_NS + i * STEP_NS for i in range(N_FRAMES)]
    # At each gate, every pose of that sweep (both agents) was out, and none of the next one.
    assert [g[1:] for g in gates] == [(i + 1, i + 1) for i in range(N_FRAMES)]
    assert stats.frames == N_FRAMES and stats.counts["/tf"] == 2 * N_FRAMES
