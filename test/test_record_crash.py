"""The recorder killed with SIGKILL mid-run, over real DDS in separate processes: the bag it
leaves is unreadable, v2x-ahd-bag-repair rebuilds it, and every message received more than one
flush period (+ delivery slack) before the kill is in it. The recording carries the publishers'
offered QoS profiles (rosbag2's metadata format) and only the requested topics as channels."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from v2x_ahd_ros.tools import ros_environment

REPO = Path(__file__).resolve().parents[1]


def _domain(offset: int) -> int:
    return 140 + (os.getpid() * 11 + offset) % 90


def _env(domain: int) -> dict[str, str]:
    env = ros_environment(domain_id=domain, for_child=True)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env["PYTHONUNBUFFERED"] = "1"
    return env


def _read(bag: Path) -> dict[str, list[bytes]]:
    from rosbags.rosbag2 import Reader

    out: dict[str, list[bytes]] = {}
    with Reader(bag) as r:
        for conn, _, raw in r.messages():
            out.setdefault(conn.topic, []).append(bytes(raw))
    return out


def test_sigkilled_recorder_bag_is_repaired(tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                            ) -> None:
    import rclpy
    from rclpy.context import Context
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from rclpy.signals import SignalHandlerOptions
    from std_msgs.msg import String

    from v2x_ahd_ros.bag.layout import get_typestore

    domain = _domain(0)
    env = _env(domain)
    for key in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "FASTRTPS_DEFAULT_PROFILES_FILE",
                "RMW_IMPLEMENTATION"):
        if key in env:
            monkeypatch.setenv(key, env[key])
    out = tmp_path / "rec"
    log = open(tmp_path / "rec.log", "w")  # noqa: SIM115 - closed below
    rec = subprocess.Popen([sys.executable, "-m", "v2x_ahd_ros.tools.record", "-o", str(out),
                            "/chatter", "/latched", "/never"], env=env, cwd=REPO, stdout=log,
                           stderr=subprocess.STDOUT)
    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("crash_pub", context=ctx)
    sent: list[tuple[float, str]] = []
    try:
        pub = node.create_publisher(String, "/chatter", QoSProfile(
            depth=50, reliability=ReliabilityPolicy.RELIABLE))
        latched = node.create_publisher(String, "/latched", QoSProfile(
            depth=1, reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.TRANSIENT_LOCAL))
        node.create_publisher(String, "/unrequested", 10).publish(String(data="x"))
        latched.publish(String(data="latched"))
        deadline = time.monotonic() + 30
        while pub.get_subscription_count() == 0 or latched.get_subscription_count() == 0:
            assert time.monotonic() < deadline, "recorder never subscribed"
            assert rec.poll() is None, (tmp_path / "rec.log").read_text()
            time.sleep(0.05)
        # 4 s at 50 Hz of ~2 KB messages (several chunks' worth of flushes), then SIGKILL.
        pad = "y" * 2000
        t_end = time.monotonic() + 4.0
        i = 0
        while time.monotonic() < t_end:
            text = f"msg {i:05d} {pad}"
            pub.publish(String(data=text))
            sent.append((time.monotonic(), text))
            i += 1
            time.sleep(0.02)
        t_kill = time.monotonic()
        rec.send_signal(signal.SIGKILL)
        rec.wait(10)
    finally:
        node.destroy_node()
        rclpy.shutdown(context=ctx)
        log.close()
    assert rec.returncode == -signal.SIGKILL
    assert not (out / "metadata.yaml").exists()            # what a killed recorder leaves
    from rosbags.rosbag2 import ReaderError

    with pytest.raises((ReaderError, FileNotFoundError)):
        _read(out)
    r = subprocess.run([sys.executable, "-m", "v2x_ahd_ros.tools.bag_repair", str(out)],
                       env=env, cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    got = _read(out)
    ts = get_typestore()
    texts = [ts.deserialize_cdr(raw, "std_msgs/msg/String").data for raw in got["/chatter"]]
    # Flushed every 0.5 s (checked every 0.25 s): everything sent > 1 s before the kill is in.
    must = [t for at, t in sent if at < t_kill - 1.0]
    assert texts[: len(must)] == must, (len(texts), len(must), r.stdout)
    assert len(texts) <= len(sent)
    assert [ts.deserialize_cdr(raw, "std_msgs/msg/String").data
            for raw in got["/latched"]] == ["latched"]
    # Only requested topics with a publisher are channels; QoS as the publishers offered.
    meta = yaml.safe_load((out / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    topics = {t["topic_metadata"]["name"]: t["topic_metadata"]
              for t in meta["topics_with_message_count"]}
    assert set(topics) == {"/chatter", "/latched"}, sorted(topics)
    chatter_qos = topics["/chatter"]["offered_qos_profiles"]
    latched_qos = topics["/latched"]["offered_qos_profiles"]
    assert isinstance(chatter_qos, list) and len(chatter_qos) == 1, chatter_qos
    assert chatter_qos[0]["reliability"] == "reliable"
    assert chatter_qos[0]["durability"] == "volatile"
    # history/depth are not announced by DDS discovery (rosbag2 records them as unknown/0 too)
    assert chatter_qos[0]["history"] in ("unknown", "keep_last", "system_default"), chatter_qos
    assert latched_qos[0]["durability"] == "transient_local"
    assert set(chatter_qos[0]) >= {"deadline", "lifespan", "liveliness",
                                   "liveliness_lease_duration",
                                   "avoid_ros_namespace_conventions"}
