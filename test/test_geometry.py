"""SE(3)/SE(2) helpers, Pose/Transform conversions, frame changes of points and boxes."""

from __future__ import annotations

import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from v2x_ahd_ros import geometry as g


def _random_quats(n: int, rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_quat_rot_round_trip_vectorized() -> None:
    rng = np.random.default_rng(0)
    q = _random_quats(200, rng)
    r = g.quat_to_rot(q)
    assert r.shape == (200, 3, 3)
    np.testing.assert_allclose(r @ np.swapaxes(r, 1, 2), np.broadcast_to(np.eye(3), r.shape),
                               atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-12)
    q2 = g.rot_to_quat(r)
    # q and -q are the same rotation: compare up to sign.
    np.testing.assert_allclose(np.abs(np.sum(q * q2, axis=1)), 1.0, atol=1e-10)
    assert (q2[:, 3] >= 0).all()


def test_known_rotation_about_z() -> None:
    T = g.se3([1.0, 2.0, 3.0], g.yaw_to_quat(np.pi / 2))
    np.testing.assert_allclose(T @ [1, 0, 0, 1], [1, 3, 3, 1], atol=1e-12)
    assert g.yaw_of(T) == pytest.approx(np.pi / 2)
    np.testing.assert_allclose(g.se2_of(T), [1, 2, np.pi / 2], atol=1e-12)
    np.testing.assert_allclose(g.se2_to_matrix(1, 2, np.pi / 2, z=3), T, atol=1e-12)


def test_rpy_round_trip_and_quat_yaw() -> None:
    rng = np.random.default_rng(1)
    rpy = np.column_stack([rng.uniform(-1, 1, 50), rng.uniform(-1.4, 1.4, 50),
                           rng.uniform(-3, 3, 50)])
    r = g.rpy_to_rot(rpy[:, 0], rpy[:, 1], rpy[:, 2])
    np.testing.assert_allclose(g.rot_to_rpy(r), rpy, atol=1e-10)
    q = g.rot_to_quat(g.rpy_to_rot(0.0, 0.0, rpy[:, 2]))
    np.testing.assert_allclose(g.quat_to_yaw(q), rpy[:, 2], atol=1e-10)


def test_inverse_and_relative_transform() -> None:
    rng = np.random.default_rng(2)
    T = g.se3(rng.normal(size=(10, 3)) * 20, _random_quats(10, rng))
    np.testing.assert_allclose(T @ g.inv_se3(T), np.broadcast_to(np.eye(4), T.shape), atol=1e-12)
    T_map_ego, T_map_agent = T[0], T[1]
    T_ego_agent = g.relative_transform(T_map_ego, T_map_agent)
    p_agent = np.array([3.0, -2.0, 1.0, 1.0])
    p_map = T_map_agent @ p_agent
    np.testing.assert_allclose(T_ego_agent @ p_agent, np.linalg.solve(T_map_ego, p_map),
                               atol=1e-9)


def test_pose_like_inputs_all_agree() -> None:
    T = g.se3([1.5, -2.0, 0.3], g.yaw_to_quat(0.7))
    d = g.matrix_to_pose_dict(T)
    ns = SimpleNamespace(position=SimpleNamespace(**d["position"]),
                         orientation=SimpleNamespace(**d["orientation"]))
    stamped = SimpleNamespace(header=None, pose=ns)
    tf = g.matrix_to_transform_dict(T)
    tf_stamped = {"header": {}, "child_frame_id": "x", "transform": tf}
    seqs = {"position": [1.5, -2.0, 0.3], "orientation": list(g.yaw_to_quat(0.7))}
    for obj in (d, ns, stamped, tf, tf_stamped, seqs):
        np.testing.assert_allclose(g.pose_to_matrix(obj), T, atol=1e-12)
    with pytest.raises(TypeError, match="Pose/Transform"):
        g.pose_to_matrix({"foo": 1})


def test_rclpy_and_rosbags_pose_messages() -> None:
    from geometry_msgs.msg import Pose, PoseStamped, Transform

    from v2x_ahd_ros.msgs import get_typestore

    rng = np.random.default_rng(3)
    T = g.se3(rng.normal(size=3), _random_quats(1, rng)[0])
    p = g.set_pose(Pose(), T)
    np.testing.assert_allclose(g.pose_to_matrix(p), T, atol=1e-12)
    ps = PoseStamped()
    g.set_pose(ps.pose, T)
    np.testing.assert_allclose(g.pose_to_matrix(ps), T, atol=1e-12)
    np.testing.assert_allclose(g.pose_to_matrix(g.set_transform(Transform(), T)), T, atol=1e-12)
    ts = get_typestore().types
    rb = ts["geometry_msgs/msg/Pose"](
        position=ts["geometry_msgs/msg/Point"](x=p.position.x, y=p.position.y, z=p.position.z),
        orientation=ts["geometry_msgs/msg/Quaternion"](
            x=p.orientation.x, y=p.orientation.y, z=p.orientation.z, w=p.orientation.w))
    np.testing.assert_allclose(g.pose_to_matrix(rb), T, atol=1e-12)


def test_transform_points_keeps_extra_columns_and_dtype() -> None:
    T = g.se3([10, 0, 0], g.yaw_to_quat(np.pi))
    pts = np.array([[1, 2, 3, 0.5], [0, 0, 0, 0.25]], dtype=np.float32)
    out = g.transform_points(T, pts)
    assert out.dtype == np.float32
    np.testing.assert_allclose(out, [[9, -2, 3, 0.5], [10, 0, 0, 0.25]], atol=1e-5)
    with pytest.raises(ValueError):
        g.transform_points(T, np.zeros((3, 2)))


def test_boxes_to_corners_known_order() -> None:
    box = np.array([[0.0, 0.0, 0.0, 4.0, 2.0, 2.0, np.pi / 2]])
    c = g.boxes_to_corners(box)[0]
    # front-right (+l/2, -w/2, bottom) rotated by 90 deg -> (1, 2, -1)
    np.testing.assert_allclose(c[0], [1, 2, -1], atol=1e-12)
    np.testing.assert_allclose(c[1], [-1, 2, -1], atol=1e-12)      # front-left
    np.testing.assert_allclose(c[2], [-1, -2, -1], atol=1e-12)     # rear-left
    np.testing.assert_allclose(c[4], [1, 2, 1], atol=1e-12)        # top above corner 0
    # bottom face counter-clockwise seen from above: positive signed area
    xy = c[:4, :2]
    area = 0.5 * np.sum(xy[:, 0] * np.roll(xy[:, 1], -1) - np.roll(xy[:, 0], -1) * xy[:, 1])
    assert area == pytest.approx(8.0)


def test_corners_round_trip_and_box_transform_matches_corners() -> None:
    rng = np.random.default_rng(4)
    n = 64
    boxes = np.column_stack([rng.uniform(-50, 50, (n, 3)), rng.uniform(1, 6, (n, 3)),
                             rng.uniform(-np.pi, np.pi, n)])
    back = g.corners_to_boxes(g.boxes_to_corners(boxes))
    np.testing.assert_allclose(back[:, :6], boxes[:, :6], atol=1e-9)
    np.testing.assert_allclose(g.wrap_angle(back[:, 6] - boxes[:, 6]), 0, atol=1e-9)
    T = g.se3([5, -3, 1], g.yaw_to_quat(2.5))
    moved = g.transform_boxes(T, boxes)
    corners_moved = g.boxes_to_corners(boxes) @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(g.boxes_to_corners(moved), corners_moved, atol=1e-9)
    assert (moved[:, 6] >= -np.pi).all() and (moved[:, 6] < np.pi).all()


def test_numpy_only_modules_import_without_torch_or_rclpy() -> None:
    code = ("import sys; import v2x_ahd_ros.geometry, v2x_ahd_ros.convert.pointcloud, "
            "v2x_ahd_ros.bag.reader, v2x_ahd_ros.bag.writer, v2x_ahd_ros.data.view; "
            "bad = [m for m in ('torch', 'rclpy') if m in sys.modules]; "
            "assert not bad, bad")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr


def test_points_in_boxes_counts_rotated_boxes() -> None:
    boxes = np.array([[0.0, 0.0, 0.0, 4.0, 2.0, 2.0, np.pi / 2],     # long along y
                      [10.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0]])
    pts = np.array([[0.0, 1.8, 0.0],     # inside box 0 (along its length)
                    [1.8, 0.0, 0.0],     # outside box 0 (its half width is 1)
                    [10.5, 0.5, 0.9],    # inside box 1
                    [10.5, 0.5, 1.1],    # above box 1
                    [0.5, -1.5, -0.5]], dtype=np.float32)
    np.testing.assert_array_equal(g.points_in_boxes(pts, boxes), [2, 1])
    np.testing.assert_array_equal(g.points_in_boxes(pts, boxes, block=2), [2, 1])
    assert g.points_in_boxes(np.zeros((0, 3)), boxes).tolist() == [0, 0]


def test_quat_to_yaw_of_non_unit_quaternions() -> None:
    yaw = np.array([0.3, 2.5, -1.2, -3.0])
    q = g.yaw_to_quat(yaw)
    unit = g.quat_to_yaw(q)
    x, y, z, w = q.T   # the unit closed form, unchanged for unit input (bit for bit)
    np.testing.assert_array_equal(unit, np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))
    # Scaled quaternions (seen from other tools) must give the same yaw; the old closed form
    # returned 0.96 rad for yaw 0.3 scaled by 2.
    np.testing.assert_allclose(g.quat_to_yaw(q * np.array([[2.0], [0.5], [3.0], [1e-3]])), yaw,
                               atol=1e-12)
    assert g.quat_to_yaw(np.zeros(4)) == 0.0


def test_points_in_boxes_many_boxes_matches_brute_force() -> None:
    rng = np.random.default_rng(3)
    boxes = np.column_stack([rng.uniform(-20, 20, (2500, 3)), rng.uniform(0.5, 4, (2500, 3)),
                             rng.uniform(-np.pi, np.pi, 2500)])
    pts = rng.uniform(-20, 20, (1000, 3)).astype(np.float32)   # > one block for 2500 boxes
    d = pts[:, None, :].astype(np.float64) - boxes[None, :, :3]
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    lx, ly = d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c
    ref = ((np.abs(lx) <= boxes[:, 3] / 2) & (np.abs(ly) <= boxes[:, 4] / 2)
           & (np.abs(d[..., 2]) <= boxes[:, 5] / 2)).sum(axis=0)
    assert ref.sum() > 0
    np.testing.assert_array_equal(g.points_in_boxes(pts, boxes), ref)
