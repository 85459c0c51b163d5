"""encoder_node with ``pose_source: tf`` in its own process: the pose comes from a tf tree.

The test publishes ``/tf_static`` base_link -> lidar (transient local, *before* the node starts:
a late joiner must still get it) and ``/tf`` map -> odom -> base_link at two stamps; a cloud
stamped between them must be shared (early mode: cloud + pose, no model) with the composed,
interpolated chain as its pose. A cloud outside the stored span waits and is dropped as
``missing_pose`` with the extrapolation named in the log."""

from __future__ import annotations

import os

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, TransformStamped
from sensor_msgs.msg import PointCloud2
from tf2_msgs.msg import TFMessage

from v2x_ahd_ros.geometry import pose_to_matrix, rpy_to_rot, set_transform
from v2x_ahd_ros.nodes import sensor_qos
from v2x_ahd_ros.nodes.testing import NodeProcess, Probe, cloud_msg, diag_values, ros_test_env
from v2x_ahd_ros.nodes.tf_listener import static_qos, tf_qos

NS = 1_000_000_000
T0 = 1_700_000_000 * NS


def T_of(x: float, y: float, z: float, roll: float = 0.0, pitch: float = 0.0,
         yaw: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rpy_to_rot(roll, pitch, yaw)
    T[:3, 3] = (x, y, z)
    return T


def _ts(parent: str, child: str, stamp: int, T: np.ndarray) -> TransformStamped:
    t = TransformStamped()
    t.header.frame_id, t.child_frame_id = parent, child
    t.header.stamp.sec, t.header.stamp.nanosec = divmod(stamp, NS)
    set_transform(t.transform, T)
    return t


def test_encoder_pose_from_tf_chain(tmp_path) -> None:
    domain = 100 + (os.getpid() * 7 + 61) % 100
    env = ros_test_env(domain)
    for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "FASTRTPS_DEFAULT_PROFILES_FILE",
              "RMW_IMPLEMENTATION"):
        os.environ[k] = env[k]
    probe = Probe(domain)
    T_map_odom = T_of(120.0, -35.0, 0.0, yaw=0.4)
    T_odom_base = [T_of(10.0, 2.0, 0.0, yaw=0.1), T_of(12.0, 2.0, 0.0, yaw=0.3)]
    T_base_lidar = T_of(1.1, 0.0, 1.75, pitch=0.03)
    # Static first, transient local: the node starts later and must still receive it.
    pub_static = probe.node.create_publisher(TFMessage, "/tf_static", static_qos())
    pub_static.publish(TFMessage(transforms=[_ts("base_link", "robot/lidar", 0, T_base_lidar)]))
    pub_tf = probe.node.create_publisher(TFMessage, "/tf", tf_qos())
    pub_cloud = probe.node.create_publisher(PointCloud2, "/robot/lidar/points", sensor_qos(5))
    poses = probe.collect(PoseStamped, "/robot/shared_pose")
    clouds = probe.collect(PointCloud2, "/robot/shared_points")
    diag = probe.collect(DiagnosticArray, "/diagnostics")
    node = NodeProcess("encoder", {"agent_id": "robot", "mode": "early", "pose_source": "tf",
                                   "sensor_frame": "robot/lidar", "world_frame": "map",
                                   "pose_wait_s": 1.0, "future_tolerance_s": -1.0,
                                   "diagnostics_period_s": 0.2},
                       env, tmp_path, namespace="/robot")
    try:
        probe.spin_until(lambda: pub_cloud.get_subscription_count() > 0
                         and pub_tf.get_subscription_count() > 0
                         and pub_static.get_subscription_count() > 0, 60.0,
                         "the encoder's subscriptions", (node,))
        for k, stamp in enumerate((T0, T0 + NS // 10)):
            pub_tf.publish(TFMessage(transforms=[_ts("map", "odom", stamp, T_map_odom),
                                                 _ts("odom", "base_link", stamp,
                                                     T_odom_base[k])]))
        probe.spin_for(0.3)
        pts = np.random.default_rng(0).uniform(-20, 20, (500, 4)).astype(np.float32)
        pts[:, 3] = 0.5
        mid = T0 + NS // 20                                       # halfway between the two
        pub_cloud.publish(cloud_msg(pts, mid, "robot/lidar"))
        probe.spin_until(lambda: len(poses) >= 1 and len(clouds) >= 1, 30.0,
                         "the shared pose and cloud", (node,))
        got = pose_to_matrix(poses[0].pose)
        expect = T_map_odom @ T_of(11.0, 2.0, 0.0, yaw=0.2) @ T_base_lidar
        np.testing.assert_allclose(got, expect, atol=1e-6)
        assert poses[0].header.frame_id == "map"
        assert poses[0].header.stamp.sec * NS + poses[0].header.stamp.nanosec == mid
        assert clouds and clouds[0].width == 500
        # Half a second past the newest /tf: cannot be looked up, dropped after pose_wait_s.
        pub_cloud.publish(cloud_msg(pts, T0 + NS // 2, "robot/lidar"))
        probe.spin_until(lambda: diag_values(diag, "robot").get("drop/missing_pose") == "1",
                         30.0, "the missing_pose drop", (node,))
        assert len(poses) == 1
        assert "into the future" in node.log()
    finally:
        code = node.stop()
        probe.close()
    assert code == 0, node.log()
