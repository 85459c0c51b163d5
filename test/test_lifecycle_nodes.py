"""Managed nodes in their own processes, driven from this test process over the lifecycle
services: unconfigured -> configure (checkpoint loaded, publishers made) -> inactive (nothing
published) -> activate (outputs flow) -> deactivate -> cleanup (publishers gone) -> configure
again; a configure that cannot load its checkpoint fails and leaves the node unconfigured; the
launcher drives the transitions by default, and its plain mode still starts nodes active."""

from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped
from sensor_msgs.msg import PointCloud2

from v2x_ahd_ros.nodes import reliable_qos, sensor_qos
from v2x_ahd_ros.nodes.testing import NodeProcess, Probe, cloud_msg, pose_msg, ros_test_env
from v2x_ahd_ros.tools.lifecycle import LifecycleClient, LifecycleError

NS = 1_000_000_000
T0 = 1_700_000_000 * NS


def _join(domain: int) -> dict[str, str]:
    env = ros_test_env(domain)
    for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "FASTRTPS_DEFAULT_PROFILES_FILE",
              "RMW_IMPLEMENTATION"):
        os.environ[k] = env[k]          # the probe joins the same graph
    return env


def _send(probe: Probe, pub_cloud, pub_pose, stamp: int) -> None:
    pts = np.random.default_rng(stamp % 1000).uniform(-20, 20, (300, 4)).astype(np.float32)
    pts[:, 3] = 0.5
    pub_pose.publish(pose_msg(np.eye(4), stamp))
    probe.spin_for(0.05)
    pub_cloud.publish(cloud_msg(pts, stamp, "robot/lidar"))


def test_encoder_lifecycle_transitions(tmp_path) -> None:
    domain = 100 + (os.getpid() * 7 + 67) % 100
    env = _join(domain)
    probe = Probe(domain)
    out = probe.collect(PointCloud2, "/robot/shared_points")
    pub_cloud = probe.node.create_publisher(PointCloud2, "/robot/lidar/points", sensor_qos(5))
    pub_pose = probe.node.create_publisher(PoseStamped, "/robot/pose", reliable_qos(10))
    node = NodeProcess("encoder", {"agent_id": "robot", "mode": "early", "autostart": False,
                                   "future_tolerance_s": -1.0},
                       env, tmp_path, namespace="/robot")
    lc = LifecycleClient(probe.node, "/robot/encoder_node", probe.executor)

    def n_pub() -> int:
        return probe.node.count_publishers("/robot/shared_points")

    def settle(seconds: float) -> None:
        probe.spin_for(seconds)
        assert node.alive(), node.log()

    try:
        lc.wait_for_services(60.0)
        assert lc.get_state() == "unconfigured"
        settle(0.5)
        assert n_pub() == 0                       # nothing exists before configure
        lc.change("configure")
        assert lc.get_state() == "inactive"
        probe.spin_until(lambda: n_pub() == 1 and pub_cloud.get_subscription_count() > 0
                         and pub_pose.get_subscription_count() > 0, 30.0,
                         "publishers/subscriptions after configure", (node,))
        _send(probe, pub_cloud, pub_pose, T0)
        settle(1.0)
        assert out == []                          # inactive: nothing is published
        lc.change("activate")
        assert lc.get_state() == "active"
        _send(probe, pub_cloud, pub_pose, T0 + NS // 10)
        probe.spin_until(lambda: len(out) == 1, 20.0, "output once active", (node,))
        assert out[0].header.stamp.sec * NS + out[0].header.stamp.nanosec == T0 + NS // 10
        lc.change("deactivate")
        assert lc.get_state() == "inactive"
        _send(probe, pub_cloud, pub_pose, T0 + 2 * NS // 10)
        settle(1.0)
        assert len(out) == 1                      # deactivated: silent again
        lc.change("cleanup")
        assert lc.get_state() == "unconfigured"
        probe.spin_until(lambda: n_pub() == 0, 20.0, "publishers released by cleanup", (node,))
        with pytest.raises(LifecycleError, match="transition 'activate' failed"):
            lc.change("activate")                 # not allowed from unconfigured
        lc.change("configure")                    # resources are built again
        lc.change("activate")
        probe.spin_until(lambda: n_pub() == 1 and pub_cloud.get_subscription_count() > 0,
                         20.0, "publishers after the second configure", (node,))
        _send(probe, pub_cloud, pub_pose, T0 + 3 * NS // 10)
        probe.spin_until(lambda: len(out) == 2, 20.0, "output after re-configure", (node,))
        lc.change("shutdown")
        assert lc.get_state() == "finalized"
        log = node.log()
        for word in ("configured", "activated", "deactivated", "cleaned up", "shut down"):
            assert word in log, (word, log[-2000:])
    finally:
        lc.destroy()
        code = node.stop()
        probe.close()
    assert code == 0, node.log()


def test_fusion_configure_loads_the_checkpoint(tmp_path) -> None:
    from v2x_ahd_ros.runtime.testing import make_random_checkpoint

    ck = make_random_checkpoint(tmp_path / "tiny.pt")
    domain = 100 + (os.getpid() * 7 + 71) % 100
    env = _join(domain)
    probe = Probe(domain)
    common = {"mode": "intermediate", "device": "cpu", "threads": 1, "autostart": False}
    bad = NodeProcess("fusion", {**common, "ego_id": "cav_0",
                                 "checkpoint": str(tmp_path / "missing.pt")},
                      env, tmp_path, namespace="/cav_0")
    good = NodeProcess("fusion", {**common, "ego_id": "cav_1", "checkpoint": str(ck)},
                       env, tmp_path, namespace="/cav_1")
    lc_bad = LifecycleClient(probe.node, "/cav_0/fusion_node", probe.executor)
    lc_good = LifecycleClient(probe.node, "/cav_1/fusion_node", probe.executor)
    try:
        lc_bad.wait_for_services(60.0)
        lc_good.wait_for_services(60.0)
        # Unconfigured: no model yet, no detections publisher.
        assert lc_good.get_state() == "unconfigured"
        assert probe.node.count_publishers("/cav_1/detections") == 0
        with pytest.raises(LifecycleError, match="'configure' failed"):
            lc_bad.change("configure", timeout=120.0)
        assert lc_bad.get_state() == "unconfigured"
        assert "missing.pt" in bad.log() and bad.alive()
        t0 = time.monotonic()
        lc_good.change("configure", timeout=120.0)
        assert lc_good.get_state() == "inactive"
        assert "model" in good.log()
        probe.spin_until(lambda: probe.node.count_publishers("/cav_1/detections") == 1, 20.0,
                         "the detections publisher after configure", (good,))
        lc_good.change("activate")
        assert lc_good.get_state() == "active"
        lc_good.change("deactivate")
        lc_good.change("cleanup")
        assert lc_good.get_state() == "unconfigured"
        probe.spin_until(lambda: probe.node.count_publishers("/cav_1/detections") == 0, 20.0,
                         "the publisher released by cleanup", (good,))
        assert time.monotonic() - t0 < 120
    finally:
        lc_bad.destroy()
        lc_good.destroy()
        codes = [bad.stop(), good.stop()]
        probe.close()
    assert codes == [0, 0], (bad.log()[-2000:], good.log()[-2000:])


@pytest.fixture(scope="module")
def tiny_bag(tmp_path_factory: pytest.TempPathFactory):
    from v2x_ahd_ros.runtime.testing import make_random_checkpoint
    from v2x_ahd_ros.sim import PRESETS, Scenario, ScenarioConfig, write_scenario

    d = tmp_path_factory.mktemp("lc_launch")
    cfg = ScenarioConfig(seed=3, layout="cross", n_frames=2, n_vehicles=4, n_cavs=2, n_rsus=0,
                         vehicle_sensor=PRESETS["tiny"], rsu_sensor=PRESETS["tiny"])
    write_scenario(d / "bag", Scenario(cfg))
    return d / "bag", make_random_checkpoint(d / "tiny.pt")


@pytest.mark.parametrize("managed", [True, False])
def test_launcher_drives_lifecycle_or_plain(tiny_bag, managed: bool) -> None:
    """Managed (default): nodes start unconfigured and the launcher configures and activates
    them; plain: they configure and activate themselves. Either way all end up active."""
    from v2x_ahd_ros.tools.launch import Launcher, node_specs_for_bag

    bag, ck = tiny_bag
    domain = 100 + (os.getpid() * 7 + (73 if managed else 79)) % 100
    env = _join(domain)
    specs = node_specs_for_bag(bag, ck, encoder_params={"device": "cpu"},
                               fusion_params={"device": "cpu"}, managed=managed,
                               keys_dir=bag.parent / "keys")     # signed, as the launcher
    assert all(s.params["autostart"] is (not managed) for s in specs)
    lines: list[str] = []
    lock = threading.Lock()

    def log(line: str) -> None:
        with lock:
            lines.append(line)

    probe = Probe(domain)
    launcher = Launcher(specs, domain_id=domain, env=env, log=log, grace=5.0)
    try:
        launcher.start()
        launcher.bring_up(timeout=180.0)
        launcher.wait_ready(timeout=120.0)
        for s in specs:
            lc = LifecycleClient(probe.node, f"{s.namespace}/{s.node_name}", probe.executor)
            try:
                assert lc.get_state(timeout=30.0) == "active", s.label
            finally:
                lc.destroy()
    finally:
        codes = launcher.stop()
        probe.close()
    text = "\n".join(lines)
    assert ("[launch] lifecycle: configure" in text) is managed, text[-3000:]
    assert set(codes.values()) <= {0}, (codes, text[-3000:])
