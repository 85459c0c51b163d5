"""Declared parameters of a node in its own process, read back over the parameter services:
descriptors from the schema (type, description, read-only, ranges), read-only parameters and
values out of range refused at run time, a changeable one applied to the running core, and a
bad value on the command line stopping the node with a clear message."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
from geometry_msgs.msg import PoseStamped
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import DescribeParameters, GetParameters, SetParameters
from sensor_msgs.msg import PointCloud2

from v2x_ahd_ros.nodes import reliable_qos, sensor_qos
from v2x_ahd_ros.nodes.testing import REPO, NodeProcess, Probe, cloud_msg, pose_msg, ros_test_env
from v2x_ahd_ros.runtime.params import EncoderNodeParams, schema

NS = 1_000_000_000
T0 = 1_700_000_000 * NS


def _call(probe: Probe, cli, req, what: str):
    assert cli.wait_for_service(timeout_sec=30.0), what
    fut = cli.call_async(req)
    probe.executor.spin_until_future_complete(fut, timeout_sec=30.0)
    assert fut.done(), what
    return fut.result()


def _set(probe: Probe, cli, name: str, value: ParameterValue):
    req = SetParameters.Request(parameters=[ParameterMsg(name=name, value=value)])
    (res,) = _call(probe, cli, req, f"set {name}").results
    return res


def test_descriptors_read_only_and_ranges(tmp_path) -> None:
    domain = 100 + (os.getpid() * 7 + 83) % 100
    env = ros_test_env(domain)
    for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "FASTRTPS_DEFAULT_PROFILES_FILE",
              "RMW_IMPLEMENTATION"):
        os.environ[k] = env[k]
    probe = Probe(domain)
    node = NodeProcess("encoder", {"agent_id": "robot", "mode": "early",
                                   "future_tolerance_s": -1.0}, env, tmp_path,
                       namespace="/robot")
    base = "/robot/encoder_node"
    describe = probe.node.create_client(DescribeParameters, f"{base}/describe_parameters")
    setp = probe.node.create_client(SetParameters, f"{base}/set_parameters")
    getp = probe.node.create_client(GetParameters, f"{base}/get_parameters")
    out = probe.collect(PointCloud2, "/robot/shared_points")
    pub_cloud = probe.node.create_publisher(PointCloud2, "/robot/lidar/points", sensor_qos(5))
    pub_pose = probe.node.create_publisher(PoseStamped, "/robot/pose", reliable_qos(10))
    try:
        specs = {s.name: s for s in schema(EncoderNodeParams)}
        res = _call(probe, describe, DescribeParameters.Request(names=list(specs)), "describe")
        got = {d.name: d for d in res.descriptors}
        assert set(got) == set(specs)
        for name, s in specs.items():
            d = got[name]
            assert d.read_only == s.read_only, name
            assert d.description == s.description.replace("`", ""), name
            if s.range is not None and s.type == "double":
                (r,) = d.floating_point_range
                assert (r.from_value, r.to_value) == s.range, name
            if s.range is not None and s.type == "integer":
                (r,) = d.integer_range
                assert (r.from_value, r.to_value) == s.range, name
        assert got["pose_wait_s"].type == ParameterType.PARAMETER_DOUBLE
        assert got["mode"].additional_constraints.startswith("one of:")

        r = _set(probe, setp, "agent_id", ParameterValue(type=ParameterType.PARAMETER_STRING,
                                                         string_value="other"))
        assert not r.successful and "read-only" in r.reason
        r = _set(probe, setp, "pose_wait_s", ParameterValue(type=ParameterType.PARAMETER_DOUBLE,
                                                            double_value=100.0))
        assert not r.successful and "range" in r.reason.lower()
        r = _set(probe, setp, "pose_wait_s", ParameterValue(type=ParameterType.PARAMETER_INTEGER,
                                                            integer_value=1))
        assert not r.successful and "type" in r.reason.lower()
        r = _set(probe, setp, "max_points", ParameterValue(type=ParameterType.PARAMETER_INTEGER,
                                                           integer_value=0))
        assert not r.successful
        # A changeable one: accepted, read back, and applied to the running core.
        r = _set(probe, setp, "max_points", ParameterValue(type=ParameterType.PARAMETER_INTEGER,
                                                           integer_value=25))
        assert r.successful, r.reason
        vals = _call(probe, getp, GetParameters.Request(names=["max_points", "agent_id"]),
                     "get").values
        assert vals[0].integer_value == 25 and vals[1].string_value == "robot"
        probe.spin_until(lambda: pub_cloud.get_subscription_count() > 0
                         and pub_pose.get_subscription_count() > 0, 30.0, "subscriptions",
                         (node,))
        pts = np.random.default_rng(1).uniform(-20, 20, (400, 4)).astype(np.float32)
        pub_pose.publish(pose_msg(np.eye(4), T0))
        probe.spin_for(0.1)
        pub_cloud.publish(cloud_msg(pts, T0, "robot/lidar"))
        probe.spin_until(lambda: len(out) == 1, 20.0, "the shared cloud", (node,))
        assert out[0].width == 25               # subsampled to the new max_points
    finally:
        code = node.stop()
        probe.close()
    assert code == 0, node.log()


def test_bad_command_line_values_stop_the_node_clearly(tmp_path) -> None:
    env = ros_test_env(100 + (os.getpid() * 7 + 89) % 100)
    cmd = [sys.executable, "-m", "v2x_ahd_ros.nodes.encoder_node", "--ros-args",
           "--params-file", str(REPO / "config" / "nodes.yaml"),
           "-p", "agent_id:=robot", "-p", "mode:=early", "-p", "pose_wait_s:=1",
           "-p", "qos_depth:=0", "-p", "pose_source:=gps"]
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    text = p.stdout + p.stderr
    assert p.returncode == 2, text
    assert "cannot start" in text
    assert "pose_wait_s" in text and "decimal point" in text
    assert "qos_depth" in text and "pose_source" in text and "gps" in text
