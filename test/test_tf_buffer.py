"""TfBuffer (v2x_ahd_ros/tf): hand-computed chains, interpolation, errors, and the bags' /tf."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from v2x_ahd_ros.geometry import inv_se3, pose_to_matrix, rpy_to_rot, se3, yaw_to_quat
from v2x_ahd_ros.tf import (
    ConnectivityError,
    ExtrapolationError,
    FrameUnknownError,
    TfBuffer,
    TfDataError,
    slerp,
)

NS = 1_000_000_000
REPO = Path(__file__).resolve().parents[1]


def T_of(x: float, y: float, z: float, roll: float = 0.0, pitch: float = 0.0,
         yaw: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rpy_to_rot(roll, pitch, yaw)
    T[:3, 3] = (x, y, z)
    return T


def robot_buffer() -> tuple[TfBuffer, dict[str, np.ndarray]]:
    """map -> odom (dynamic), odom -> base_link (dynamic), base_link -> lidar (static)."""
    buf = TfBuffer()
    T = {"map_odom": T_of(100.0, -20.0, 0.0, yaw=0.3),
         "odom_base": T_of(5.0, 2.0, 0.1, roll=0.02, pitch=-0.01, yaw=1.1),
         "base_lidar": T_of(1.2, 0.0, 1.9, pitch=0.05)}
    buf.set_transform_matrix("map", "odom", 10 * NS, T["map_odom"])
    buf.set_transform_matrix("odom", "base_link", 10 * NS, T["odom_base"])
    buf.set_transform_matrix("base_link", "lidar", 0, T["base_lidar"], static=True)
    return buf, T


def test_chain_composes_by_hand() -> None:
    buf, T = robot_buffer()
    expect = T["map_odom"] @ T["odom_base"] @ T["base_lidar"]
    got = buf.lookup("map", "lidar", 10 * NS)
    np.testing.assert_allclose(got, expect, atol=1e-12)
    # A lidar point 10 m ahead lands where the hand-composed chain puts it.
    p = np.array([10.0, 0.0, 0.0, 1.0])
    np.testing.assert_allclose(got @ p, expect @ p, atol=1e-9)
    # Reverse direction and an intermediate pair.
    np.testing.assert_allclose(buf.lookup("lidar", "map", 10 * NS), inv_se3(expect), atol=1e-12)
    np.testing.assert_allclose(buf.lookup("odom", "lidar", 10 * NS),
                               T["odom_base"] @ T["base_lidar"], atol=1e-12)
    np.testing.assert_allclose(buf.lookup("lidar", "lidar", 10 * NS), np.eye(4))
    assert buf.frames() == ["base_link", "lidar", "map", "odom"]
    assert buf.parent_of("lidar") == "base_link" and buf.is_static("lidar")


def test_siblings_through_common_ancestor() -> None:
    buf = TfBuffer()
    A, B = T_of(3.0, 4.0, 1.8, yaw=0.5), T_of(-30.0, 8.0, 4.9, yaw=-2.0)
    buf.set_transform_matrix("map", "cav_0/lidar", NS, A)
    buf.set_transform_matrix("map", "rsu_0/lidar", NS, B, static=True)
    np.testing.assert_allclose(buf.lookup("cav_0/lidar", "rsu_0/lidar", NS), inv_se3(A) @ B,
                               atol=1e-12)


def test_interpolation_linear_translation_and_slerp() -> None:
    buf = TfBuffer()
    buf.set_transform("map", "odom", 0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
    buf.set_transform("map", "odom", 2 * NS, (10.0, -4.0, 2.0), yaw_to_quat(np.pi / 2))
    got = buf.lookup("map", "odom", NS)                          # halfway
    np.testing.assert_allclose(got, T_of(5.0, -2.0, 1.0, yaw=np.pi / 4), atol=1e-12)
    got = buf.lookup("map", "odom", NS // 2)                     # a quarter of the way
    np.testing.assert_allclose(got, T_of(2.5, -1.0, 0.5, yaw=np.pi / 8), atol=1e-12)
    # A rotation about a tilted axis: slerp at alpha is the same axis, alpha times the angle.
    axis = np.array([1.0, 2.0, 2.0]) / 3.0
    ang = 2.0
    q1 = np.r_[axis * np.sin(ang / 2), np.cos(ang / 2)]
    q = slerp(np.array([0.0, 0.0, 0.0, 1.0]), q1, 0.3)
    np.testing.assert_allclose(q, np.r_[axis * np.sin(0.3 * ang / 2), np.cos(0.3 * ang / 2)],
                               atol=1e-12)
    # q and -q are one rotation: the short arc is taken (no 360 degree swing).
    np.testing.assert_allclose(np.abs(slerp(q1, -q1, 0.5)), np.abs(q1), atol=1e-12)


def test_interpolation_through_a_chain_at_the_sweep_stamp() -> None:
    buf, T = robot_buffer()
    T2 = T_of(6.0, 2.0, 0.1, roll=0.02, pitch=-0.01, yaw=1.1)     # moved 1 m along x of odom
    buf.set_transform_matrix("odom", "base_link", 11 * NS, T2)
    buf.set_transform_matrix("map", "odom", 11 * NS, T["map_odom"])
    mid = buf.lookup("map", "lidar", 10 * NS + NS // 2)
    Tmid = T_of(5.5, 2.0, 0.1, roll=0.02, pitch=-0.01, yaw=1.1)
    np.testing.assert_allclose(mid, T["map_odom"] @ Tmid @ T["base_lidar"], atol=1e-12)


def test_latest_common_time() -> None:
    buf, T = robot_buffer()
    buf.set_transform_matrix("odom", "base_link", 12 * NS, T["odom_base"])
    # map->odom ends at 10 s, odom->base_link at 12 s: the latest common time is 10 s.
    np.testing.assert_allclose(buf.lookup("map", "lidar"),
                               buf.lookup("map", "lidar", 10 * NS), atol=1e-12)


def test_errors_name_the_problem() -> None:
    buf, _ = robot_buffer()
    with pytest.raises(FrameUnknownError, match=r"frame 'camera' does not exist.*base_link"):
        buf.lookup("map", "camera", 10 * NS)
    buf.set_transform("world", "rsu_0/lidar", 10 * NS, (0, 0, 5), (0, 0, 0, 1))
    with pytest.raises(ConnectivityError, match=r"roots 'world' and 'map'"):
        buf.lookup("rsu_0/lidar", "lidar", 10 * NS)
    future = r"0\.500 s into the future on edge 'odom' -> 'base_link'"
    with pytest.raises(ExtrapolationError, match=future) as exc:
        buf.lookup("map", "lidar", 10 * NS + NS // 2)
    assert exc.value.direction == "future" and exc.value.by_s == pytest.approx(0.5)
    assert exc.value.reason == "tf_extrapolation"
    with pytest.raises(ExtrapolationError, match=r"2\.000 s into the past") as exc:
        buf.lookup("map", "lidar", 8 * NS)
    assert exc.value.direction == "past"
    # The static edge alone is valid at every stamp.
    buf.lookup("base_link", "lidar", 123)


def test_extrapolation_limit_holds_the_end_value() -> None:
    buf = TfBuffer(max_extrapolation_s=0.05)
    buf.set_transform("map", "cav_0/lidar", NS, (1.0, 2.0, 3.0), (0, 0, 0, 1))
    np.testing.assert_allclose(buf.lookup("map", "cav_0/lidar", NS + 40_000_000)[:3, 3],
                               (1.0, 2.0, 3.0))
    with pytest.raises(ExtrapolationError, match=r"0\.060 s into the future.*limit 0\.050 s"):
        buf.lookup("map", "cav_0/lidar", NS + 60_000_000)


def test_cache_drops_old_dynamic_data_static_never_expires() -> None:
    buf = TfBuffer(cache_time_s=1.0)
    buf.set_transform("base_link", "lidar", 0, (0, 0, 2), (0, 0, 0, 1), static=True)
    for k in range(30):                                      # 3 s of odometry at 10 Hz
        buf.set_transform("odom", "base_link", k * NS // 10, (k * 0.1, 0, 0), (0, 0, 0, 1))
    # 2.9 s is the newest; older than 1.9 s is gone, the static edge stays.
    np.testing.assert_allclose(buf.lookup("odom", "lidar", 2 * NS)[:3, 3], (2.0, 0.0, 2.0),
                               atol=1e-12)
    with pytest.raises(ExtrapolationError, match="into the past"):
        buf.lookup("odom", "lidar", NS)
    with pytest.raises(TfDataError, match="older than the newest") as exc:
        buf.set_transform("odom", "base_link", 0, (0, 0, 0), (0, 0, 0, 1))
    assert exc.value.reason == "tf_old_data"
    np.testing.assert_allclose(buf.lookup("base_link", "lidar", 10**15)[:3, 3], (0, 0, 2))


@pytest.mark.parametrize("args, reason", [
    (("map", "map", 0, (0, 0, 0), (0, 0, 0, 1)), "tf_self_transform"),
    (("", "lidar", 0, (0, 0, 0), (0, 0, 0, 1)), "tf_empty_frame"),
    (("map", "lidar", 0, (0, np.nan, 0), (0, 0, 0, 1)), "tf_nonfinite"),
    (("map", "lidar", 0, (0, 0, 0), (0, 0, 0, 0)), "tf_denormalized"),
    (("map", "lidar", 0, (0, 0, 0), (0, 0, 0.5, 0.5)), "tf_denormalized"),
    (("map", "lidar", 0, (0, 0), (0, 0, 0, 1)), "tf_bad_transform"),
])
def test_bad_transforms_are_refused(args: tuple, reason: str) -> None:
    buf = TfBuffer()
    with pytest.raises(TfDataError) as exc:
        buf.set_transform(*args)
    assert exc.value.reason == reason
    assert buf.frames() == []


def test_leading_slash_and_loops() -> None:
    buf = TfBuffer()
    buf.set_transform("/map", "/odom", 0, (1, 0, 0), (0, 0, 0, 1))
    np.testing.assert_allclose(buf.lookup("map", "/odom", 0)[:3, 3], (1, 0, 0))
    buf.set_transform("a", "b", 0, (0, 0, 0), (0, 0, 0, 1))
    buf.set_transform("b", "a", 0, (0, 0, 0), (0, 0, 0, 1))
    with pytest.raises(ConnectivityError, match="loop"):
        buf.lookup("map", "a", 0)


def test_lookup_waits_for_data_from_another_thread() -> None:
    buf, T = robot_buffer()
    stamp = 10 * NS + NS // 10

    def late() -> None:
        time.sleep(0.2)
        buf.set_transform_matrix("map", "odom", 11 * NS, T["map_odom"])
        buf.set_transform_matrix("odom", "base_link", 11 * NS, T["odom_base"])

    with pytest.raises(ExtrapolationError, match=r"after waiting 0\.050 s"):
        buf.lookup("map", "lidar", stamp, timeout_s=0.05)
    th = threading.Thread(target=late)
    t0 = time.monotonic()
    th.start()
    got = buf.lookup("map", "lidar", stamp, timeout_s=5.0)
    waited = time.monotonic() - t0
    th.join()
    assert 0.15 < waited < 4.0
    np.testing.assert_allclose(got, T["map_odom"] @ T["odom_base"] @ T["base_lidar"],
                               atol=1e-12)


def test_message_objects_and_refused_entries() -> None:
    class Obj:      # duck-typed message (rclpy, rosbags and plain objects look alike)
        def __init__(self, **kw: object) -> None:
            self.__dict__.update(kw)

    def ts(parent: str, child: str, sec: int, x: float, qw: float) -> Obj:
        return Obj(header=Obj(stamp=Obj(sec=sec, nanosec=0), frame_id=parent),
                   child_frame_id=child,
                   transform=Obj(translation=Obj(x=x, y=0.0, z=0.0),
                                 rotation=Obj(x=0.0, y=0.0, z=0.0, w=qw)))

    buf = TfBuffer()
    errs = buf.add_tf_message(Obj(transforms=[ts("map", "odom", 1, 2.0, 1.0),
                                            ts("odom", "base", 1, 1.0, 0.0)]))
    assert [e.reason for e in errs] == ["tf_denormalized"]
    np.testing.assert_allclose(buf.lookup("map", "odom", NS)[:3, 3], (2, 0, 0))
    with pytest.raises(TfDataError, match="not a TransformStamped"):
        buf.set_transform_stamped(Obj(header=None))


@pytest.mark.parametrize("name, n_poses", [("sample_test_000", 10 * 3),
                                           ("sample_train_000", 15 * 3)])
def test_sample_bag_tf_matches_the_poses(name: str, n_poses: int) -> None:
    """Every sweep of the sample bags has map -> <agent>/lidar on /tf; the buffer's lookup at
    the sweep stamp equals the bag's /<agent>/pose, and between sweeps it interpolates."""
    from rosbags.highlevel import AnyReader

    bag = REPO / "bags" / name
    buf = TfBuffer(cache_time_s=60.0)
    poses: dict[tuple[str, int], np.ndarray] = {}
    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.topic == "/tf" or c.topic.endswith("/pose")]
        for conn, _t, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == "/tf":
                assert buf.add_tf_message(msg) == []
            else:
                stamp = msg.header.stamp.sec * NS + msg.header.stamp.nanosec
                poses[(conn.topic.split("/")[1], stamp)] = pose_to_matrix(msg.pose)
    assert len(poses) == n_poses
    for (agent, stamp), T in poses.items():
        np.testing.assert_allclose(buf.lookup("map", f"{agent}/lidar", stamp), T, atol=1e-9)
    stamps = sorted(s for a, s in poses if a == "cav_0")
    s0, s1 = stamps[3], stamps[4]
    mid = buf.lookup("map", "cav_0/lidar", (s0 + s1) // 2)
    np.testing.assert_allclose(mid[:3, 3], (poses[("cav_0", s0)][:3, 3]
                                            + poses[("cav_0", s1)][:3, 3]) / 2, atol=1e-6)
    with pytest.raises(ExtrapolationError, match="into the future"):
        buf.lookup("map", "cav_0/lidar", stamps[-1] + NS)
    # Relative pose of two agents = the training view's T_ego_agent.
    other = sorted({a for a, _ in poses} - {"cav_0"})[-1]
    rel = buf.lookup("cav_0/lidar", f"{other}/lidar", s0)
    np.testing.assert_allclose(rel, inv_se3(poses[("cav_0", s0)]) @ poses[(other, s0)],
                               atol=1e-9)


def test_imports_without_rclpy_or_torch() -> None:
    code = "import sys, v2x_ahd_ros.tf; print('rclpy' in sys.modules, 'torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, cwd=REPO)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False", "False"]


def test_se3_helper_consistency() -> None:
    # The buffer stores (t, q) and rebuilds matrices; geometry.se3 agrees on the convention.
    buf = TfBuffer()
    q = np.array([0.1, -0.2, 0.3, 0.9])
    q /= np.linalg.norm(q)
    buf.set_transform("map", "x", 0, (1, 2, 3), q)
    np.testing.assert_allclose(buf.lookup("map", "x", 0), se3((1, 2, 3), q), atol=1e-12)
