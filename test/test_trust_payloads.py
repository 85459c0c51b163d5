"""Signed late (boxes) and early (cloud) payloads at the real nodes (separate processes, DDS).

Two encoder nodes (cav_0, rsu_0) sign an attestation of every payload on /<agent>/shared_auth;
the fusion node requires signatures (shipped default), takes each agent's pose from its verified
attestation and checks the payload's digest. A hostile publisher then tries, for the trusted agent
cav_2 (whose key the test holds, no encoder running): an unsigned payload + shared pose (refused:
``unsigned``, the unsigned pose is ignored) and a correctly attested payload changed in transit
(``payload_mismatch``). Real detections continue after each.
"""

from __future__ import annotations

import os
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import UInt32
from v2x_ahd_msgs.msg import CooperativeFeature
from vision_msgs.msg import Detection3D, Detection3DArray, ObjectHypothesisWithPose

from v2x_ahd_ros.convert.detections import fill_detection_array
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
from v2x_ahd_ros.security import Signer, generate_key
from v2x_ahd_ros.security.attest import attest_payload
from v2x_ahd_ros.security.keys import trust_path

MS = 1_000_000
AGENTS = ("cav_0", "rsu_0")
FUSION = "cav_0/fusion"


@pytest.fixture(scope="module")
def ck(tmp_path_factory):
    return make_random_checkpoint(tmp_path_factory.mktemp("ck") / "tiny.pt")


class Rig:
    def __init__(self, tmp, ck, mode, domain):
        self.env = ros_test_env(domain)
        for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "FASTRTPS_DEFAULT_PROFILES_FILE",
                  "RMW_IMPLEMENTATION"):
            os.environ[k] = self.env[k]
        keys = tmp / "keys"
        generate_key(keys, "cav_0")
        generate_key(keys, "rsu_0", "infrastructure")
        generate_key(keys, "cav_2")
        self.cav2 = Signer.from_file(keys / "cav_2.key", "cav_2")
        frame, infos = toy_frame(0)
        self.info = {i.name: i for i in infos}
        common = {"checkpoint": str(ck), "device": "cpu", "threads": 1, "mode": mode,
                  "diagnostics_period_s": 0.3, "warn_period_s": 0.2}
        self.procs = [NodeProcess("encoder", {**common, "agent_id": a,
                                              "agent_type": self.info[a].agent_type,
                                              "sensor_height": float(self.info[a].sensor_height),
                                              "pose_wait_s": 2.0,
                                              "signing_key": str(keys / f"{a}.key")},
                                  self.env, tmp, namespace=f"/{a}") for a in AGENTS]
        self.fusion = NodeProcess("fusion", {**common, "ego_id": "cav_0", "wait_s": 1.0,
                                             "max_age_s": 0.05,
                                             "trust_file": str(trust_path(keys))},
                                  self.env, tmp, namespace="/cav_0")
        self.procs.append(self.fusion)
        self.probe = Probe(domain)
        self.dets = self.probe.collect(Detection3DArray, "/cav_0/detections")
        self.fused = self.probe.collect(UInt32, "/cav_0/fusion_node/agents_fused")
        self.diag = self.probe.collect(DiagnosticArray, "/diagnostics")
        q = reliable_qos(10)
        self.pub_cloud = {a: self.probe.node.create_publisher(PointCloud2, f"/{a}/lidar/points",
                                                              sensor_qos(5)) for a in AGENTS}
        self.pub_pose = {a: self.probe.node.create_publisher(PoseStamped, f"/{a}/pose", q)
                         for a in AGENTS}
        payload = Detection3DArray if mode == "late" else PointCloud2
        suffix = "detections_local" if mode == "late" else "shared_points"
        self.pub_c2 = self.probe.node.create_publisher(payload, f"/cav_2/{suffix}", q)
        self.pub_c2_pose = self.probe.node.create_publisher(PoseStamped, "/cav_2/shared_pose", q)
        self.pub_c2_auth = self.probe.node.create_publisher(CooperativeFeature,
                                                            "/cav_2/shared_auth", q)
        self.mode = mode
        ids = set(AGENTS) | {FUSION}
        self.probe.spin_until(
            lambda: ids <= {st.hardware_id for a in self.diag for st in a.status}
            and all(p.get_subscription_count() > 0 for p in self.pub_cloud.values())
            and self.pub_c2_auth.get_subscription_count() > 0,
            90, "nodes ready", tuple(self.procs))

    def send_real(self, stamp):
        frame, _ = toy_frame(stamp)
        for a in AGENTS:
            self.pub_pose[a].publish(pose_msg(frame.poses[a], stamp))
        self.probe.spin_for(0.1)
        for a in AGENTS:
            self.pub_cloud[a].publish(cloud_msg(frame.clouds[a], stamp, f"{a}/lidar"))

    def wait_frame(self, stamp, timeout=60):
        self.probe.spin_until(lambda: any(d.header.stamp.sec * 10**9 + d.header.stamp.nanosec
                                          == stamp for d in self.dets), timeout,
                              f"detections of {stamp}", tuple(self.procs))
        self.probe.spin_for(0.1)
        return next(d for d in self.dets
                    if d.header.stamp.sec * 10**9 + d.header.stamp.nanosec == stamp)

    def hostile_payload(self, stamp, shift=0.0):
        if self.mode == "late":
            boxes = np.array([[8.0 + shift, 1.0, -0.8, 4.0, 1.8, 1.5, 0.1]])
            return fill_detection_array(Detection3DArray(), stamp, "cav_2/lidar", boxes, [0.99],
                                        ["vehicle"], None, Detection3D, ObjectHypothesisWithPose)
        pts = np.random.default_rng(0).normal(size=(300, 4)).astype(np.float32)
        pts[:, 0] += 8.0 + shift
        pts[:, 3] = 0.5
        return cloud_msg(pts, stamp, "cav_2/lidar")

    def drops(self, key):
        return int(diag_values(self.diag, FUSION).get(f"drop/{key}", 0))

    def wait_drops(self, keys, what):
        self.probe.spin_until(lambda: all(self.drops(k) >= n for k, n in keys.items()), 20,
                              f"{what}: {diag_values(self.diag, FUSION)}", tuple(self.procs))

    def close(self):
        codes = [p.stop() for p in self.procs]
        self.probe.close()
        return codes


@pytest.mark.parametrize("mode", ["late", "early"])
def test_signed_payloads_fuse_and_forged_ones_are_refused(tmp_path, ck, mode):
    domain = 100 + (os.getpid() * 7 + (31 if mode == "late" else 37)) % 100
    rig = Rig(tmp_path, ck, mode, domain)
    try:
        t = (time.time_ns() // MS) * MS
        rig.send_real(t)
        rig.wait_frame(t)
        assert rig.fused[-1].data == 2                    # both agents' signed payloads
        v = diag_values(rig.diag, FUSION)
        assert int(v.get("count/unsigned_accepted", 0)) == 0, v
        # unsigned payload + an unsigned shared pose for cav_2 (trusted agent)
        t2 = t + 100 * MS
        rig.pub_c2_pose.publish(pose_msg(np.eye(4), t2))
        rig.pub_c2.publish(rig.hostile_payload(t2))
        # a properly attested payload, changed in transit
        t3 = t + 200 * MS
        att = attest_payload(CooperativeFeature(), rig.hostile_payload(t3), "detections"
                             if mode == "late" else "points", rig.cav2, agent_type=0,
                             sequence=1, T_map_sensor=np.eye(4))
        rig.pub_c2_auth.publish(att)
        rig.pub_c2.publish(rig.hostile_payload(t3, shift=5.0))
        rig.wait_drops({"unsigned": 1, "payload_mismatch": 1}, "forged payloads refused")
        v = diag_values(rig.diag, FUSION)
        assert int(v.get("count/shared_pose_ignored", 0)) >= 1, v
        log = rig.fusion.log()
        assert "no verified attestation" in log and "does not match its signed" in log
        # real detections continue
        t4 = t + 300 * MS
        rig.send_real(t4)
        rig.wait_frame(t4)
        assert rig.fused[-1].data == 2
    finally:
        codes = rig.close()
    assert codes == [0, 0, 0], [p.log()[-2000:] for p in rig.procs]
