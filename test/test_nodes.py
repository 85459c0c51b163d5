"""Real nodes in separate processes over DDS: 3 encoder nodes + the ego fusion node on a tiny
random-init checkpoint publish exactly the offline model's detections for the same frames; late
and early modes likewise (early with one pose from /tf); SIGINT ends every node with status 0."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, TransformStamped
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Float64, UInt32, UInt64
from tf2_msgs.msg import TFMessage
from vision_msgs.msg import Detection3DArray
from visualization_msgs.msg import MarkerArray

from v2x_ahd_ros.convert.detections import detections_to_boxes
from v2x_ahd_ros.data.view import build_sample
from v2x_ahd_ros.geometry import set_transform
from v2x_ahd_ros.model.checkpoint import load_checkpoint
from v2x_ahd_ros.model.inference import predict_samples
from v2x_ahd_ros.nodes import reliable_qos, sensor_qos
from v2x_ahd_ros.nodes.testing import (
    NodeProcess,
    Probe,
    cloud_msg,
    diag_values,
    pose_msg,
    ros_test_env,
)
from v2x_ahd_ros.runtime.testing import make_random_checkpoint, toy_frame

AGENTS = ("cav_0", "cav_1", "rsu_0")


def _domain(offset: int) -> int:
    return 100 + (os.getpid() * 7 + offset) % 100


def offline(ck, frame, infos, mode, ego="cav_0"):
    """The offline path on the same frame (the strategy's ``detect_batch``, through
    ``model.inference.predict_samples``) -> boxes in the true ego frame."""
    model, cfg, _ = load_checkpoint(ck)
    s = build_sample(frame, infos, ego, cfg.grid)
    ((_, det),) = list(predict_samples(model, [s], mode=mode))
    shift = next(i.sensor_height for i in infos if i.name == ego) - cfg.grid.ref_sensor_height
    boxes = det.boxes.numpy().astype(np.float64).reshape(-1, 7)
    boxes[:, 2] -= shift
    return s, boxes, det.scores.numpy().astype(np.float64)


class Rig:
    """Encoder processes for ``agents`` + a fusion process for cav_0, and a probe."""

    def __init__(self, tmp_path, ck, mode, agents, domain, tf_agents=(), **fusion_kw):
        self.env = ros_test_env(domain)
        for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "FASTRTPS_DEFAULT_PROFILES_FILE",
                  "RMW_IMPLEMENTATION"):
            os.environ[k] = self.env[k]          # the probe joins the same graph
        self.frames, self.infos = [], None
        common = {"checkpoint": str(ck), "device": "cpu", "threads": 1, "mode": mode,
                  "future_tolerance_s": 5.0}
        self.procs = []
        _, infos = toy_frame()
        self.info = {i.name: i for i in infos}
        for name in agents:
            i = self.info[name]
            self.procs.append(NodeProcess("encoder", {**common, "agent_id": name,
                                                      "agent_type": i.agent_type,
                                                      "sensor_height": float(i.sensor_height),
                                                      "pose_wait_s": 2.0,
                                                      "pose_source": ("tf" if name in tf_agents
                                                                      else "pose")},
                                          self.env, tmp_path, namespace=f"/{name}"))
        fk = {**common, "ego_id": "cav_0", "agents": list(agents), "wait_s": 3.0,
              "max_age_s": 0.05, "ego_sensor_height": 1.8, **fusion_kw}
        self.fusion = NodeProcess("fusion", fk, self.env, tmp_path, namespace="/cav_0")
        self.procs.append(self.fusion)
        self.probe = Probe(domain)
        self.dets = self.probe.collect(Detection3DArray, "/cav_0/detections")
        self.markers = self.probe.collect(MarkerArray, "/cav_0/markers")
        self.agents_fused = self.probe.collect(UInt32, "/cav_0/fusion_node/agents_fused")
        self.bytes = self.probe.collect(UInt64, "/cav_0/fusion_node/bytes_received")
        self.latency = self.probe.collect(Float64, "/cav_0/fusion_node/latency_ms")
        self.diag = self.probe.collect(DiagnosticArray, "/diagnostics")
        self.pub_cloud = {a: self.probe.node.create_publisher(PointCloud2, f"/{a}/lidar/points",
                                                              sensor_qos(5)) for a in agents}
        self.pub_pose = {a: self.probe.node.create_publisher(PoseStamped, f"/{a}/pose",
                                                             reliable_qos(10))
                         for a in agents if a not in tf_agents}
        self.pub_tf = self.probe.node.create_publisher(TFMessage, "/tf", reliable_qos(10))
        self.agents, self.tf_agents = agents, tf_agents

    def wait_ready(self, timeout=90.0):
        ids = set(self.agents) | {"cav_0/fusion"}

        def ready():
            seen = {st.hardware_id for arr in self.diag for st in arr.status}
            subs = all(self.pub_cloud[a].get_subscription_count() > 0 for a in self.agents)
            subs &= all(p.get_subscription_count() > 0 for p in self.pub_pose.values())
            subs &= not self.tf_agents or self.pub_tf.get_subscription_count() > 0
            return ids <= seen and subs
        self.probe.spin_until(ready, timeout, "all nodes ready", tuple(self.procs))

    def send(self, frame):
        for a, pub in self.pub_pose.items():
            pub.publish(pose_msg(frame.poses[a], frame.stamp_ns))
        if self.tf_agents:
            tf = TFMessage()
            for a in self.tf_agents:
                ts = TransformStamped()
                ts.header.stamp.sec, ts.header.stamp.nanosec = divmod(frame.stamp_ns, 10**9)
                ts.header.frame_id, ts.child_frame_id = "map", f"{a}/lidar"
                set_transform(ts.transform, frame.poses[a])
                tf.transforms.append(ts)
            self.pub_tf.publish(tf)
        self.probe.spin_for(0.1)
        for a in self.agents:
            self.pub_cloud[a].publish(cloud_msg(frame.clouds[a], frame.stamp_ns, f"{a}/lidar"))

    def close(self):
        codes = {p.log_path.name: p.stop() for p in self.procs}
        self.probe.close()
        return codes


@pytest.fixture(scope="module")
def ck(tmp_path_factory):
    return make_random_checkpoint(tmp_path_factory.mktemp("ck") / "tiny.pt")


def _frames(n=2):
    base = (time.time_ns() // 1_000_000_000) * 1_000_000_000
    return [toy_frame(base + k * 100_000_000, seed=k)[0] for k in range(n)]


def _canonical(boxes, scores):
    """Order by score (descending), ties by position (rounded: live and offline differ ~1e-6)."""
    b = np.round(np.asarray(boxes, np.float64).reshape(-1, 7), 2)
    return np.lexsort((b[:, 1], b[:, 0], -np.round(np.asarray(scores, np.float64), 4)))


def _check_detections(rig, frames, ck, mode, atol=1e-4):
    n0 = len(rig.dets)
    for k, f in enumerate(frames):
        rig.send(f)
        rig.probe.spin_until(lambda k=k: len(rig.dets) >= n0 + k + 1, 60,
                             f"detections of frame {k}", tuple(rig.procs))
    for msg, f in zip(rig.dets[n0:], frames, strict=True):
        got = detections_to_boxes(msg)
        # Equal scores (an untrained model has many) may come in either order: compare sets.
        o = _canonical(got.boxes, got.scores)
        got.boxes, got.scores = got.boxes[o], got.scores[o]
        sec, nsec = divmod(f.stamp_ns, 1_000_000_000)
        assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (sec, nsec)
        assert msg.header.frame_id == "cav_0/lidar"
        s, boxes, scores = offline(ck, f, [rig.info[a] for a in rig.agents], mode)
        o = _canonical(boxes, scores)
        boxes, scores = boxes[o], scores[o]
        assert len(boxes) >= 3, "the random model should find some boxes"
        assert got.boxes.shape == boxes.shape
        np.testing.assert_allclose(got.boxes, boxes, atol=atol)
        np.testing.assert_allclose(got.scores, scores, atol=atol)
        assert set(got.classes) == {"vehicle"}


def test_intermediate_pipeline_equals_offline(tmp_path, ck):
    frames = _frames(2)
    rig = Rig(tmp_path, ck, "intermediate", AGENTS, _domain(1))
    try:
        rig.wait_ready()
        _check_detections(rig, frames, ck, "intermediate")
        rig.probe.spin_until(lambda: len(rig.agents_fused) >= 2 and len(rig.markers) >= 2
                             and len(rig.bytes) >= 2, 10, "fusion side topics")
        assert [m.data for m in rig.agents_fused[-2:]] == [3, 3]
        # 3 fp16 maps (dense, or the smaller value-bitmask encoding: at least the masks) + headers
        dense = 4 * 16 * 32 * 2
        assert all(3 * dense // 16 < b.data < 3 * (dense + 1000) for b in rig.bytes)
        assert all(0 < m.data < 60_000 for m in rig.latency)
        mk = rig.markers[-1].markers
        assert mk[0].action == 3 and len(mk) == 2 + len(rig.dets[-1].detections)
        assert mk[1].lifetime.nanosec > 0 or mk[1].lifetime.sec > 0
        rig.probe.spin_for(1.2)                  # one more diagnostics period
        fv = diag_values(rig.diag, "cav_0/fusion")
        assert fv and not any(k.startswith("drop/") for k in fv), fv
        assert int(fv["count/frames"]) == 2
    finally:
        codes = rig.close()
    assert all(c == 0 for c in codes.values()), codes


@pytest.mark.parametrize("mode", ["late", "early"])
def test_late_and_early_pipelines_equal_offline(tmp_path, ck, mode):
    frames = _frames(1)
    agents = ("cav_0", "rsu_0")          # two agents keep the process count (and time) down
    # early: the RSU's pose comes from /tf (map -> rsu_0/lidar) instead of a PoseStamped topic
    rig = Rig(tmp_path, ck, mode, agents, _domain(2 if mode == "late" else 3),
              tf_agents=("rsu_0",) if mode == "early" else ())
    try:
        rig.wait_ready()
        _check_detections(rig, frames, ck, mode)
        rig.probe.spin_until(lambda: len(rig.agents_fused) > 0, 10, "agents_fused")
        assert rig.agents_fused[-1].data == 2
    finally:
        codes = rig.close()
    assert all(c == 0 for c in codes.values()), codes
