"""The one ROS boundary (v2x_ahd_ros.convert): stamps, the PointCloud2 builder, poses/tf, shims."""

from __future__ import annotations

import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from v2x_ahd_ros.convert.detections import boxes_to_rosbags_msg, detections_to_boxes
from v2x_ahd_ros.convert.pointcloud import CloudClasses, cloud_msg, cloud_to_xyzi
from v2x_ahd_ros.convert.poses import TfEdge, pose_stamped_rosbags, tf_edges, tf_message_rosbags
from v2x_ahd_ros.convert.stamps import (
    ns_to_stamp,
    seconds_to_ns,
    set_duration,
    set_stamp,
    stamp_to_ns,
)
from v2x_ahd_ros.geometry import pose_to_matrix, rpy_to_rot
from v2x_ahd_ros.msgs import get_typestore

T0 = 1_700_000_000_123_456_789


def _cloud(n: int = 500, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    p = rng.uniform(-60, 60, (n, 4)).astype(np.float32)
    p[:, 3] = rng.uniform(0, 1, n)
    return p


def test_stamps_round_trip_and_refuse_what_ros_time_cannot_hold() -> None:
    assert ns_to_stamp(T0) == (1_700_000_000, 123_456_789)
    assert stamp_to_ns(SimpleNamespace(sec=1_700_000_000, nanosec=123_456_789)) == T0
    assert stamp_to_ns({"sec": 2, "nanosec": 5}) == 2_000_000_005
    s = set_stamp(SimpleNamespace(sec=0, nanosec=0), T0)
    assert (s.sec, s.nanosec) == (1_700_000_000, 123_456_789)
    with pytest.raises(ValueError, match="negative stamp -1 ns"):
        ns_to_stamp(-1)
    with pytest.raises(ValueError, match="past the int32 seconds"):
        ns_to_stamp(2**31 * 1_000_000_000)
    # float seconds -> exact ns (int(0.3 * 1e9) would give 299999999)
    assert seconds_to_ns(0.3) == 300_000_000 and seconds_to_ns(2.3) == 2_300_000_000
    d = set_duration(SimpleNamespace(sec=0, nanosec=0), -0.25)
    assert (d.sec, d.nanosec) == (-1, 750_000_000)


def test_one_cloud_builder_for_rosbags_messages_round_trips_through_cdr() -> None:
    ts = get_typestore()
    pts = _cloud()
    msg = cloud_msg(CloudClasses.from_typestore(ts), pts, T0, "cav_0/lidar")
    raw = ts.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2")
    back = ts.deserialize_cdr(raw, "sensor_msgs/msg/PointCloud2")
    assert stamp_to_ns(back.header.stamp) == T0 and back.header.frame_id == "cav_0/lidar"
    got, stats = cloud_to_xyzi(back)
    np.testing.assert_array_equal(got, pts)
    assert stats.n_out == 500 and back.point_step == 16 and back.is_dense


def test_one_cloud_builder_for_rclpy_messages() -> None:
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import PointCloud2, PointField

    pts = _cloud(300, seed=1)
    pts[7, 0] = np.nan
    msg = cloud_msg(CloudClasses.from_message_classes(PointCloud2, PointField), pts, T0, "f")
    assert isinstance(msg, PointCloud2) and not msg.is_dense
    back = deserialize_message(serialize_message(msg), PointCloud2)
    got, stats = cloud_to_xyzi(back)
    assert stats.nonfinite_dropped == 1
    np.testing.assert_array_equal(got, np.delete(pts, 7, axis=0))
    assert stamp_to_ns(back.header.stamp) == T0


def test_rosbags_bytes_read_by_rclpy_equal_the_rclpy_built_message() -> None:
    # (Raw CDR bytes may differ in alignment padding, so compare decoded messages.)
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import PointCloud2, PointField

    pts = _cloud(50, seed=2)
    a = get_typestore().serialize_cdr(
        cloud_msg(CloudClasses.from_typestore(get_typestore()), pts, T0, "x"),
        "sensor_msgs/msg/PointCloud2")
    b = cloud_msg(CloudClasses.from_message_classes(PointCloud2, PointField), pts, T0, "x")
    assert deserialize_message(bytes(a), PointCloud2) == b


def test_pose_and_tf_messages_round_trip() -> None:
    ts = get_typestore()
    T = np.eye(4)
    T[:3, :3] = rpy_to_rot(0.1, -0.2, 2.5)
    T[:3, 3] = (10.0, -4.0, 1.9)
    ps = ts.deserialize_cdr(ts.serialize_cdr(pose_stamped_rosbags(ts, T, T0, "map"),
                                             "geometry_msgs/msg/PoseStamped"),
                            "geometry_msgs/msg/PoseStamped")
    np.testing.assert_allclose(pose_to_matrix(ps), T, atol=1e-12)
    msg = tf_message_rosbags(ts, [TfEdge("map", "odom", T0, T), TfEdge("odom", "base", T0 + 5,
                                                                      np.eye(4))])
    back = ts.deserialize_cdr(ts.serialize_cdr(msg, "tf2_msgs/msg/TFMessage"),
                              "tf2_msgs/msg/TFMessage")
    edges = tf_edges(back)
    assert [(e.parent, e.child, e.stamp_ns) for e in edges] == [("map", "odom", T0),
                                                                ("odom", "base", T0 + 5)]
    np.testing.assert_allclose(edges[0].T, T, atol=1e-12)
    bad = {"transforms": [{"header": {"frame_id": "/map", "stamp": {"sec": 0, "nanosec": 0}},
                           "child_frame_id": "x", "transform": {
                               "translation": {"x": np.nan, "y": 0, "z": 0},
                               "rotation": {"x": 0, "y": 0, "z": 0, "w": 1}}}]}
    with pytest.raises(ValueError, match="tf map -> x: non-finite transform"):
        tf_edges(bad)


def test_detections_round_trip_through_the_moved_module() -> None:
    ts = get_typestore()
    boxes = np.array([[1.0, 2.0, 0.5, 4.2, 1.8, 1.5, 0.7], [-3.0, 8.0, 0.4, 4.0, 1.9, 1.6, -2.9]])
    msg = boxes_to_rosbags_msg(ts, T0, "map", boxes, scores=[0.9, 0.4], classes=["car", "van"],
                               ids=[3, 4])
    back = detections_to_boxes(ts.deserialize_cdr(
        ts.serialize_cdr(msg, "vision_msgs/msg/Detection3DArray"),
        "vision_msgs/msg/Detection3DArray"))
    np.testing.assert_allclose(back.boxes, boxes, atol=1e-9)
    assert back.classes == ["car", "van"] and back.ids == ["3", "4"]


def test_runtime_markers_is_convert_markers() -> None:
    from v2x_ahd_ros.convert.markers import build_marker_array
    from v2x_ahd_ros.runtime import markers

    assert markers.build_marker_array is build_marker_array


def test_convert_imports_without_rclpy() -> None:
    code = ("import sys; import v2x_ahd_ros.convert.stamps, v2x_ahd_ros.convert.pointcloud, "
            "v2x_ahd_ros.convert.detections, v2x_ahd_ros.convert.poses, "
            "v2x_ahd_ros.convert.markers, v2x_ahd_ros.bag.reader, v2x_ahd_ros.importer.pcd, "
            "v2x_ahd_ros.importer.user_bag, v2x_ahd_ros.importer.dair; "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('rclpy', 'sensor_msgs', "
            "'torch')]; print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr


def test_cdr_header_stamp_reads_the_serialized_header() -> None:
    from v2x_ahd_ros.convert.stamps import cdr_header_stamp

    ts = get_typestore()
    raw = ts.serialize_cdr(cloud_msg(CloudClasses.from_typestore(ts), _cloud(3), T0, "f"),
                           "sensor_msgs/msg/PointCloud2")
    assert cdr_header_stamp(raw) == T0
    with pytest.raises(ValueError, match="too short"):
        cdr_header_stamp(b"\x00\x01\x00")
    with pytest.raises(ValueError, match="unsupported CDR encapsulation 0x0007"):
        cdr_header_stamp(b"\x00\x07" + bytes(20))
