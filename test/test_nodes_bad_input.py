"""Bad input at the real nodes (separate processes over DDS): every kind gets a drop counter in
/diagnostics, the nodes stay alive and keep publishing for the good inputs, SIGINT exits 0."""

from __future__ import annotations

import array
import os
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import UInt32
from v2x_ahd_msgs.msg import CooperativeFeature
from vision_msgs.msg import Detection3DArray

from v2x_ahd_ros.features import DTYPE_FLOAT32, fill_feature_msg
from v2x_ahd_ros.nodes import reliable_qos, sensor_qos
from v2x_ahd_ros.nodes.testing import (
    NodeProcess,
    Probe,
    cloud_msg,
    diag_values,
    pose_msg,
    ros_test_env,
)
from v2x_ahd_ros.runtime.diagnostics import Diagnostics
from v2x_ahd_ros.runtime.encoder_core import EncoderCore, EncoderParams
from v2x_ahd_ros.runtime.model_runner import ModelRunner
from v2x_ahd_ros.runtime.testing import make_random_checkpoint, toy_frame

MS = 1_000_000


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bad")
    ck = make_random_checkpoint(tmp / "tiny.pt")
    domain = 100 + (os.getpid() * 7 + 11) % 100
    env = ros_test_env(domain)
    for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "FASTRTPS_DEFAULT_PROFILES_FILE",
              "RMW_IMPLEMENTATION"):
        os.environ[k] = env[k]
    common = {"checkpoint": str(ck), "device": "cpu", "threads": 1, "warn_period_s": 0.5,
              "diagnostics_period_s": 0.5}
    enc = NodeProcess("encoder", {**common, "agent_id": "cav_1", "max_points": 3000,
                                  "pose_wait_s": 0.3, "future_tolerance_s": 1.0},
                      env, tmp, namespace="/cav_1")
    fus = NodeProcess("fusion", {**common, "ego_id": "cav_0", "agents": ["cav_0", "cav_1"],
                                 "wait_s": 0.3, "max_age_s": 0.15, "future_tolerance_s": 1.0,
                                 "discovery_period_s": 0.3}, env, tmp, namespace="/cav_0")
    probe = Probe(domain)
    r = type("Rig", (), {})()
    r.enc, r.fus, r.probe, r.procs = enc, fus, probe, (enc, fus)
    r.diag = probe.collect(DiagnosticArray, "/diagnostics")
    r.feat = probe.collect(CooperativeFeature, "/cav_1/feature")
    r.dets = probe.collect(Detection3DArray, "/cav_0/detections")
    r.fused = probe.collect(UInt32, "/cav_0/fusion_node/agents_fused")
    r.pub_cloud = probe.node.create_publisher(PointCloud2, "/cav_1/lidar/points", sensor_qos(5))
    r.pub_pose = probe.node.create_publisher(PoseStamped, "/cav_1/pose", reliable_qos(20))
    q = reliable_qos(20)
    r.pub_ego = probe.node.create_publisher(CooperativeFeature, "/cav_0/feature", q)
    r.pub_f1 = probe.node.create_publisher(CooperativeFeature, "/cav_1/feature", q)
    r.pub_rsu = probe.node.create_publisher(CooperativeFeature, "/rsu_9/feature", q)
    # The ego's and cav_1's features computed here with the same checkpoint (as cav_0's encoder)
    runner = ModelRunner.from_checkpoint(ck, device="cpu")
    frame, infos = toy_frame(0)
    r.frame, r.infos = frame, {i.name: i for i in infos}
    r.runner = runner
    r.t0 = (time.time_ns() // 1_000_000_000) * 1_000_000_000
    probe.spin_until(lambda: {"cav_1", "cav_0/fusion"} <= {st.hardware_id for a in r.diag
                                                           for st in a.status}
                     and r.pub_cloud.get_subscription_count() > 0
                     and r.pub_ego.get_subscription_count() > 0
                     and r.pub_rsu.get_subscription_count() > 0,
                     90, "encoder and fusion nodes ready", r.procs)
    yield r
    codes = [p.stop() for p in r.procs]
    probe.close()
    assert codes == [0, 0], [p.log()[-2000:] for p in r.procs]


def feature_fields(rig, agent, stamp):
    core = EncoderCore(EncoderParams(agent_id=agent), rig.runner, Diagnostics(agent, print))
    core.on_pose(stamp, rig.frame.poses[agent], stamp)
    (o,) = core.on_cloud(rig.frame.clouds[agent], stamp, stamp)
    return o.feature


def feature_msg(fields, **over):
    f = dict(fields)
    f.update(over)
    return fill_feature_msg(CooperativeFeature(), f)


def wait_diag(rig, hw, pred, what, timeout=20):
    try:
        rig.probe.spin_until(lambda: pred(diag_values(rig.diag, hw)), timeout, what, rig.procs)
    except AssertionError as exc:
        raise AssertionError(f"{what}: last diagnostics of {hw}: {diag_values(rig.diag, hw)}"
                             f"\n{exc}") from None
    return diag_values(rig.diag, hw)


def _drops(v, key):
    return int(v.get(f"drop/{key}", 0))


def test_encoder_survives_bad_clouds_and_poses(rig):
    p, t0 = rig.probe, rig.t0
    cloud = rig.frame.clouds["cav_1"]
    n_feat = len(rig.feat)

    def good(stamp):
        rig.pub_pose.publish(pose_msg(rig.frame.poses["cav_1"], stamp))
        p.spin_for(0.05)
        rig.pub_cloud.publish(cloud_msg(cloud, stamp, "cav_1/lidar"))

    good(t0 + 100 * MS)
    p.spin_until(lambda: len(rig.feat) > n_feat, 30, "first good feature", rig.procs)
    # malformed: 1000 points announced, 100 bytes of data
    bad = cloud_msg(cloud[:1000], t0 + 200 * MS, "cav_1/lidar")
    bad.data = array.array("B", bytes(bad.data)[:100])
    rig.pub_pose.publish(pose_msg(rig.frame.poses["cav_1"], t0 + 200 * MS))
    rig.pub_cloud.publish(bad)
    p.spin_for(0.15)
    # empty, all-NaN
    rig.pub_cloud.publish(cloud_msg(np.zeros((0, 4), np.float32), t0 + 200 * MS, "cav_1/lidar"))
    p.spin_for(0.15)
    rig.pub_cloud.publish(cloud_msg(np.full((500, 4), np.nan, np.float32), t0 + 200 * MS,
                                    "cav_1/lidar"))
    p.spin_for(0.15)
    # missing pose (no pose near 300 ms), then out of order (older than 100 ms), then future
    rig.pub_cloud.publish(cloud_msg(cloud, t0 + 300 * MS, "cav_1/lidar"))
    p.spin_for(0.5)
    rig.pub_cloud.publish(cloud_msg(cloud, t0 + 50 * MS, "cav_1/lidar"))
    p.spin_for(0.15)
    future = time.time_ns() + 30 * 1_000_000_000
    rig.pub_cloud.publish(cloud_msg(cloud, future, "cav_1/lidar"))
    p.spin_for(0.15)
    # a pose with a zero quaternion
    zq = pose_msg(np.eye(4), t0 + 400 * MS)
    zq.pose.orientation.w = 0.0
    rig.pub_pose.publish(zq)
    p.spin_for(0.15)
    # 10x the usual cloud with some NaN points: subsampled to max_points, still published
    big = np.concatenate([cloud] * 10)
    big[::5, 1] = np.nan
    n_before = len(rig.feat)
    rig.pub_pose.publish(pose_msg(rig.frame.poses["cav_1"], t0 + 500 * MS))
    p.spin_for(0.05)
    rig.pub_cloud.publish(cloud_msg(big, t0 + 500 * MS, "cav_1/lidar"))
    p.spin_until(lambda: len(rig.feat) > n_before, 30, "feature of the 10x cloud", rig.procs)
    assert rig.feat[-1].header.stamp.nanosec == 500 * MS
    v = wait_diag(rig, "cav_1", lambda v: all(_drops(v, k) >= 1 for k in (
        "malformed_cloud", "empty_cloud", "missing_pose", "out_of_order", "future_stamp",
        "bad_quaternion")) and int(v.get("count/subsampled", 0)) >= 1, "encoder drop counters")
    assert _drops(v, "empty_cloud") >= 2                     # empty + all-NaN
    assert int(v.get("count/nonfinite_points", 0)) >= 2
    log = rig.enc.log()
    assert "malformed_cloud" in log and "truncated data" in log
    assert "ns on /cav_1/lidar/points:" in log          # the real topic, not a placeholder
    assert "subsampled deterministically" in log
    good(t0 + 600 * MS)                                       # still working
    p.spin_until(lambda: rig.feat[-1].header.stamp.nanosec == 600 * MS, 30, "good feature",
                 rig.procs)
    assert rig.enc.alive()


def test_fusion_survives_bad_features(rig):
    p = rig.probe
    t = rig.t0 + 2_000 * MS
    ego = feature_fields(rig, "cav_0", t)
    f1 = feature_fields(rig, "cav_1", t)
    c, h, w = f1["shape"]
    bad = [
        feature_msg(f1, shape=[c, h, w // 2]),                                   # shape
        feature_msg(f1, dtype=DTYPE_FLOAT32),                                    # dtype
        feature_msg(f1, grid={**f1["grid"], "cell_x": 0.8}),                     # grid
        feature_msg(f1, model_id="deadbeef0000"),                                # model_id
        feature_msg(f1, payload=f1["payload"][: len(f1["payload"]) // 2]),      # truncated
        feature_msg(f1, encoding=0,                                               # NaN
                    payload=np.full(c * h * w, np.nan, "<f2").tobytes()),
        feature_msg(f1, agent_id="cav_7"),                                       # mismatch
    ]
    for m in bad:
        rig.pub_f1.publish(m)
    rig.pub_rsu.publish(feature_msg({**f1, "agent_id": "rsu_9"}))                # unknown
    rig.pub_f1.publish(b"\x00\x01\x00\x00garbage")                               # undecodable
    p.spin_for(0.3)
    n_det = len(rig.dets)
    # good pair (+ a duplicate of cav_1): fused with both agents
    rig.pub_f1.publish(feature_msg(f1))
    rig.pub_f1.publish(feature_msg(f1))
    rig.pub_ego.publish(feature_msg(ego))
    p.spin_until(lambda: any(d.header.stamp.sec * 10**9 + d.header.stamp.nanosec == t
                             for d in rig.dets[n_det:]), 30, "fused detections", rig.procs)
    p.spin_until(lambda: rig.fused and rig.fused[-1].data == 2, 5, "agents_fused 2")
    # stale: cav_1 far behind the last ego sweep; ego going backwards; ego in the future
    rig.pub_f1.publish(feature_msg(feature_fields(rig, "cav_1", t - 1_000 * MS)))
    rig.pub_ego.publish(feature_msg(feature_fields(rig, "cav_0", t - 100 * MS)))
    future = time.time_ns() + 30 * 1_000_000_000
    rig.pub_ego.publish(feature_msg(feature_fields(rig, "cav_0", future)))
    reasons = ("shape", "dtype", "grid", "model_id", "truncated", "nonfinite", "agent_mismatch",
               "unknown_agent", "malformed", "duplicate_agent", "stale", "out_of_order",
               "future_stamp")
    v = wait_diag(rig, "cav_0/fusion", lambda v: all(_drops(v, k) >= 1 for k in reasons),
                  "fusion drop counters")
    assert all(_drops(v, k) >= 1 for k in reasons), v
    log = rig.fus.log()
    for words in ("not in the agents list", "model_id 'deadbeef0000'", "expected", "rsu_9"):
        assert words in log, words
    # nobody else heard: ego-only detections keep coming
    t2 = t + 1_000 * MS
    n_det = len(rig.dets)
    rig.pub_ego.publish(feature_msg(feature_fields(rig, "cav_0", t2)))
    p.spin_until(lambda: len(rig.dets) > n_det and rig.fused[-1].data == 1, 30,
                 "ego-only detections", rig.procs)
    assert rig.fus.alive() and rig.enc.alive()


def test_missing_required_parameter_exits_nonzero(tmp_path):
    env = ros_test_env(100 + (os.getpid() * 7 + 13) % 100)
    p = NodeProcess("encoder", {"mode": "early"}, env, tmp_path)     # no agent_id
    p.proc.wait(60)
    assert p.stop() == 2
    assert "parameter agent_id is required" in p.log()


def test_sigusr1_dumps_the_node_threads_and_the_node_keeps_running(tmp_path):
    """What the launcher asks of a node that ignores SIGINT/SIGTERM before it kills it."""
    import signal

    env = ros_test_env(100 + (os.getpid() * 7 + 17) % 100)
    p = NodeProcess("encoder", {"mode": "early", "agent_id": "cav_9"}, env, tmp_path)
    deadline = time.monotonic() + 60
    while "ready" not in p.log() and p.alive() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert "ready" in p.log(), p.log()
    p.proc.send_signal(signal.SIGUSR1)
    while "most recent call first" not in p.log() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert "most recent call first" in p.log() and "run_node" in p.log(), p.log()
    assert p.alive()
    assert p.stop() == 0
