"""Marker descriptions (``runtime.markers.marker_dicts``) -> visualization_msgs/MarkerArray.

The message classes are handed in by the caller (a node), so this module imports no ROS.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from v2x_ahd_ros.convert.stamps import set_duration, set_stamp

__all__ = ["build_marker_array"]


def build_marker_array(dicts: list[dict[str, Any]], marker_array_cls: Any, marker_cls: Any,
                       point_cls: Any) -> Any:
    """Marker descriptions -> ``visualization_msgs/MarkerArray`` (classes passed by the node)."""
    arr = marker_array_cls()
    for d in dicts:
        m = marker_cls()
        m.header.frame_id = d["frame_id"]
        set_stamp(m.header.stamp, d["stamp_ns"])
        m.ns, m.id, m.type, m.action = d["ns"], int(d["id"]), int(d["type"]), int(d["action"])
        m.pose.position.x, m.pose.position.y, m.pose.position.z = map(float, d["position"])
        m.pose.orientation.w = 1.0
        m.scale.x, m.scale.y, m.scale.z = map(float, d["scale"])
        m.color.r, m.color.g, m.color.b, m.color.a = map(float, d["color"])
        set_duration(m.lifetime, d["lifetime_s"])        # rounded to the nanosecond
        m.text = d["text"]
        # rclpy needs one Point object per vertex (K * 28 of them); tolist() converts the whole
        # array to Python floats in C instead of one numpy scalar cast per coordinate.
        m.points = [point_cls(x=x, y=y, z=z)
                    for x, y, z in np.asarray(d["points"], dtype=np.float64).tolist()]
        arr.markers.append(m)
    return arr
