"""Floods and huge clouds against a real encoder node (shipped compact checkpoint) in its own
process over DDS: 200 malformed clouds per second (garbage CDR the middleware cannot
deserialize, truncated data, impossible layouts) do not keep the good sweeps from being
encoded, every cloud is counted (received = processed + dropped by reason + lost in the
middleware), and a 5 M-point cloud is refused (or, without a byte limit, subsampled from the raw
buffer) without growing the node's resident memory by more than 100 MB."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from rclpy.serialization import serialize_message
from sensor_msgs.msg import PointCloud2
from v2x_ahd_msgs.msg import CooperativeFeature

from v2x_ahd_ros.bag.reader import BagReader
from v2x_ahd_ros.nodes import reliable_qos, sensor_qos
from v2x_ahd_ros.nodes.testing import (
    NodeProcess,
    Probe,
    cloud_msg,
    diag_values,
    pose_msg,
    ros_test_env,
)

REPO = Path(__file__).resolve().parents[1]
CKPT = REPO / "checkpoints" / "compact.pt"


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise AssertionError(f"no VmRSS for pid {pid}")


def _malformed(k: int, stamp_ns: int) -> bytes:
    """Serialized 'clouds' no consumer may use, of several kinds (round robin)."""
    good = serialize_message(cloud_msg(np.ones((64, 4), np.float32), stamp_ns, "cav_0/lidar"))
    kind = k % 4
    if kind == 0:
        return good[: len(good) // 2]                   # truncated CDR: undeserializable
    if kind == 1:
        return bytes([0, 1, 0, 0]) + os.urandom(40)     # random bytes after the encapsulation
    m = cloud_msg(np.ones((64, 4), np.float32), stamp_ns, "cav_0/lidar")
    if kind == 2:
        m.point_step = 0                                # impossible layout
    else:
        m.width = 10_000                                # data far shorter than declared
    return serialize_message(m)


class Rig:
    def __init__(self, tmp: Path, domain: int, **enc_params) -> None:
        env = ros_test_env(domain)
        for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "FASTRTPS_DEFAULT_PROFILES_FILE",
                  "FASTDDS_DEFAULT_PROFILES_FILE", "RMW_IMPLEMENTATION",
                  "RMW_FASTRTPS_USE_QOS_FROM_XML"):
            os.environ[k] = env[k]
        reader = BagReader(REPO / "bags" / "sample_test_000")
        frames = []
        for f in reader.frames():
            frames.append(f)
            if len(frames) == 10:
                break
        self.frames = frames
        self.enc = NodeProcess("encoder", {"checkpoint": str(CKPT), "device": "cpu",
                                           "threads": 1, "agent_id": "cav_0",
                                           "diagnostics_period_s": 0.5, "warn_period_s": 5.0,
                                           "future_tolerance_s": -1.0, **enc_params},
                               env, tmp, namespace="/cav_0")
        self.probe = Probe(domain, "flood_probe")
        self.diag = self.probe.collect(DiagnosticArray, "/diagnostics")
        self.feat = self.probe.collect(CooperativeFeature, "/cav_0/feature", reliable_qos(200))
        self.pub_cloud = self.probe.node.create_publisher(PointCloud2, "/cav_0/lidar/points",
                                                          sensor_qos(50))
        self.pub_pose = self.probe.node.create_publisher(PoseStamped, "/cav_0/pose",
                                                         reliable_qos(200))
        self.probe.spin_until(lambda: "cav_0" in {st.hardware_id for a in self.diag
                                                  for st in a.status}
                              and self.pub_cloud.get_subscription_count() > 0
                              and self.pub_pose.get_subscription_count() > 0,
                              120, "encoder ready", (self.enc,))

    def values(self) -> dict[str, str]:
        n = len(self.diag)
        self.probe.spin_until(lambda: len(self.diag) >= n + 2, 10, "diagnostics")
        return diag_values(self.diag, "cav_0")

    def close(self) -> int:
        code = self.enc.stop()
        self.probe.close()
        return code


def _n(v: dict[str, str], key: str) -> int:
    return int(v.get(key, "0"))


@pytest.fixture
def domain() -> int:
    return 30 + (os.getpid() * 13) % 60


def test_flood_of_malformed_clouds_keeps_good_sweeps(tmp_path: Path, domain: int) -> None:
    rig = Rig(tmp_path, domain)                        # shipped qos_depth (config/nodes.yaml)
    try:
        t0 = (time.time_ns() // 1_000_000_000) * 1_000_000_000
        good = [serialize_message(cloud_msg(f.clouds["cav_0"], t0 + i * 100_000_000,
                                            "cav_0/lidar")) for i, f in
                enumerate(rig.frames * 10)]
        n_good = 100                                      # 10 s at 10 Hz
        bad_sent = 0
        start = time.monotonic()
        for i in range(n_good):
            stamp = t0 + i * 100_000_000
            rig.pub_pose.publish(pose_msg(rig.frames[0].poses["cav_0"], stamp))   # parked: no jumps
            rig.pub_cloud.publish(good[i])
            # 20 malformed clouds spread over the next 100 ms: 200 per second
            for k in range(20):
                rig.pub_cloud.publish(_malformed(bad_sent, stamp + k))
                bad_sent += 1
                due = start + i * 0.1 + (k + 1) * 0.005
                rig.probe.spin_for(max(0.0, due - time.monotonic()))
        rig.probe.spin_until(lambda: len(rig.feat) >= n_good, 15, "features of the good sweeps",
                             (rig.enc,))
    except AssertionError:
        pass            # the ratio below says how many came through
    finally:
        rig.probe.spin_for(1.0)
        v = rig.values()
        code = rig.close()
    processed = len({(m.header.stamp.sec, m.header.stamp.nanosec) for m in rig.feat})
    ratio = processed / n_good
    print(f"flood: {processed}/{n_good} good sweeps encoded ({ratio:.1%}) under {bad_sent} "
          f"malformed clouds at 200/s; diagnostics {v}")
    assert code == 0
    assert ratio >= 0.95, (processed, v)
    # Every cloud is accounted for: received = published + drops; lost ones are reported.
    received = _n(v, "count/received")
    drops = {k: int(x) for k, x in v.items() if k.startswith("drop/")}
    assert _n(v, "count/published") == processed
    assert received == processed + sum(n for k, n in drops.items() if k != "drop/dds_lost")
    # one publisher: sequence gaps count what never arrived, so nothing goes unaccounted
    assert received + drops.get("drop/dds_lost", 0) == n_good + bad_sent
    assert drops.get("drop/malformed_cloud", 0) >= 0.9 * bad_sent


@pytest.mark.parametrize("limit", [64_000_000, 0])
def test_huge_cloud_bounded_memory(tmp_path: Path, domain: int, limit: int) -> None:
    rig = Rig(tmp_path, domain + 1 + (limit > 0), max_cloud_bytes=limit)
    try:
        t0 = (time.time_ns() // 1_000_000_000) * 1_000_000_000
        # Warm up with ordinary sweeps so the baseline includes the model's working memory.
        for i in range(5):
            stamp = t0 + i * 100_000_000
            rig.pub_pose.publish(pose_msg(rig.frames[0].poses["cav_0"], stamp))
            rig.probe.spin_for(0.05)
            rig.pub_cloud.publish(cloud_msg(rig.frames[i].clouds["cav_0"], stamp, "cav_0/lidar"))
            rig.probe.spin_for(0.3)
        rig.probe.spin_until(lambda: len(rig.feat) >= 5, 20, "warm-up features", (rig.enc,))
        rig.probe.spin_for(1.0)
        before = _rss_mb(rig.enc.proc.pid)
        rng = np.random.default_rng(0)
        n = 5_000_000
        big = np.column_stack([rng.uniform(-50, 50, (n, 2)), rng.uniform(-2, 1, n),
                               rng.uniform(0, 1, n)]).astype(np.float32)
        msg = cloud_msg(big, 0, "cav_0/lidar")
        del big
        key = "drop/cloud_too_large" if limit else "count/subsampled"
        # Best effort over shared memory: an 80 MB sample can be lost whole (counted as
        # dds_lost by the node); send again until one arrives.
        for attempt in range(4):
            stamp = t0 + (10 + attempt) * 100_000_000
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
            rig.pub_pose.publish(pose_msg(rig.frames[0].poses["cav_0"], stamp))
            rig.probe.spin_for(0.05)
            rig.pub_cloud.publish(msg)
            try:
                rig.probe.spin_until(lambda: _n(diag_values(rig.diag, "cav_0"), key) >= 1, 15,
                                     f"the 5 M-point cloud counted under {key}", (rig.enc,))
                break
            except AssertionError:
                if attempt == 3:
                    raise
        del msg
        if not limit:
            rig.probe.spin_until(lambda: len(rig.feat) >= 6, 20, "its feature", (rig.enc,))
        rig.probe.spin_for(1.0)
        after = _rss_mb(rig.enc.proc.pid)
    finally:
        code = rig.close()
    print(f"5 M-point cloud, max_cloud_bytes={limit}: encoder RSS {before:.0f} -> "
          f"{after:.0f} MB (+{after - before:.0f} MB)")
    assert code == 0
    assert after - before <= 100.0, (before, after)


def test_discovery_caps_subscriptions(tmp_path: Path, domain: int) -> None:
    """Fusion in discovery mode (no agents list) facing 24 fake agents' topics: it subscribes
    at most max_discovered_topics (ego included) and counts every refused topic once."""
    from v2x_ahd_ros.runtime.testing import make_random_checkpoint

    env = ros_test_env(domain + 5)
    for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "FASTRTPS_DEFAULT_PROFILES_FILE",
              "FASTDDS_DEFAULT_PROFILES_FILE", "RMW_IMPLEMENTATION",
              "RMW_FASTRTPS_USE_QOS_FROM_XML"):
        os.environ[k] = env[k]
    ck = make_random_checkpoint(tmp_path / "tiny.pt")
    fus = NodeProcess("fusion", {"checkpoint": str(ck), "device": "cpu", "threads": 1,
                                 "ego_id": "cav_0", "agents": [""], "discovery_period_s": 0.2,
                                 "diagnostics_period_s": 0.5, "max_discovered_topics": 8},
                      env, tmp_path, namespace="/cav_0")
    probe = Probe(domain + 5, "discovery_probe")
    diag = probe.collect(DiagnosticArray, "/diagnostics")
    try:
        probe.spin_until(lambda: "cav_0/fusion" in {st.hardware_id for a in diag
                                                    for st in a.status}, 90, "fusion ready",
                         (fus,))
        pubs = [probe.node.create_publisher(CooperativeFeature, f"/fake_{k:02d}/feature", 1)
                for k in range(24)]
        probe.spin_until(lambda: int(diag_values(diag, "cav_0/fusion").get(
            "drop/discovery_cap", "0")) >= 24 + 1 - 8, 30, "refused topics counted", (fus,))
        probe.spin_for(1.5)                              # several more discovery rounds
        v = diag_values(diag, "cav_0/fusion")
        matched = sum(p.get_subscription_count() for p in pubs)
    finally:
        code = fus.stop()
        probe.close()
    assert code == 0
    assert matched == 8 - 1                               # the ego's own topic is one of the 8
    assert int(v["drop/discovery_cap"]) == 24 - 7         # each refused topic counted once
