"""Poses and transforms <-> 4x4 matrices: PoseStamped, TransformStamped, tf2_msgs/TFMessage.

Reading is duck-typed (rclpy, rosbags, dicts); :func:`pose_to_matrix`, :func:`set_pose` and
:func:`set_transform` live in ``geometry.py`` (re-exported here). Building rosbags messages takes a
typestore, so this module imports no ROS.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from v2x_ahd_ros.convert.stamps import ns_to_stamp, stamp_to_ns
from v2x_ahd_ros.geometry import pose_to_matrix, se3_to_tq, set_pose, set_transform

__all__ = ["TfEdge", "pose_stamped_rosbags", "pose_to_matrix", "set_pose", "set_transform",
           "tf_edges", "tf_message_rosbags"]


@dataclass(frozen=True)
class TfEdge:
    """One TransformStamped: ``T_parent_child`` (child-frame points -> parent frame)."""

    parent: str
    child: str
    stamp_ns: int
    T: np.ndarray


def tf_edges(msg: Any) -> list[TfEdge]:
    """A TFMessage-like (``transforms`` of TransformStamped) -> its edges, frames stripped of '/'.

    Raises ValueError naming the edge when a transform is not a finite pose.
    """
    out = []
    g = (lambda o, k: o[k]) if isinstance(msg, dict) else getattr
    for ts in g(msg, "transforms"):
        h = g(ts, "header")
        parent, child = str(g(h, "frame_id")).lstrip("/"), str(g(ts, "child_frame_id")).lstrip("/")
        try:
            T = pose_to_matrix(g(ts, "transform"))
        except (ValueError, TypeError, AttributeError, KeyError) as e:
            raise ValueError(f"tf {parent} -> {child}: not a transform ({e})") from e
        if not np.isfinite(T).all():
            raise ValueError(f"tf {parent} -> {child}: non-finite transform")
        out.append(TfEdge(parent, child, stamp_to_ns(g(h, "stamp")), T))
    return out


def _header(typestore: Any, stamp_ns: int, frame_id: str) -> Any:
    t = typestore.types
    sec, nsec = ns_to_stamp(stamp_ns)
    return t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                                    frame_id=frame_id)


def pose_stamped_rosbags(typestore: Any, T: np.ndarray, stamp_ns: int, frame_id: str) -> Any:
    """4x4 -> rosbags ``geometry_msgs/PoseStamped``."""
    t = typestore.types
    tr, q = se3_to_tq(np.asarray(T, dtype=np.float64))
    pose = t["geometry_msgs/msg/Pose"](
        position=t["geometry_msgs/msg/Point"](x=tr[0], y=tr[1], z=tr[2]),
        orientation=t["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))
    return t["geometry_msgs/msg/PoseStamped"](header=_header(typestore, stamp_ns, frame_id),
                                              pose=pose)


def tf_message_rosbags(typestore: Any, edges: Iterable[TfEdge]) -> Any:
    """Edges -> rosbags ``tf2_msgs/TFMessage`` (the typestore must know tf2_msgs)."""
    t = typestore.types
    V, Q = t["geometry_msgs/msg/Vector3"], t["geometry_msgs/msg/Quaternion"]
    out = []
    for e in edges:
        tr, q = se3_to_tq(np.asarray(e.T, dtype=np.float64))
        out.append(t["geometry_msgs/msg/TransformStamped"](
            header=_header(typestore, e.stamp_ns, e.parent), child_frame_id=e.child,
            transform=t["geometry_msgs/msg/Transform"](
                translation=V(x=tr[0], y=tr[1], z=tr[2]),
                rotation=Q(x=q[0], y=q[1], z=q[2], w=q[3]))))
    return t["tf2_msgs/msg/TFMessage"](transforms=out)
