"""Bag layout: topic names, message type names, the plain-Python agent list (see bags/README.md)."""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from typing import Any

from v2x_ahd_ros.convert.stamps import ns_to_stamp, stamp_to_ns

__all__ = [
    "AGENTS_TOPIC",
    "AGENTS_TYPE",
    "AGENT_INFRASTRUCTURE",
    "AGENT_VEHICLE",
    "CLOUD_TYPE",
    "DETECTIONS_TYPE",
    "GT_TOPIC",
    "POSE_TYPE",
    "TF_TOPIC",
    "TF_TYPE",
    "AgentInfo",
    "agent_from_topic",
    "detections_topic",
    "get_typestore",
    "ns_to_sec_nanosec",
    "stamp_to_ns",
    "pose_topic",
    "points_topic",
    "sensor_frame",
]

log = logging.getLogger(__name__)

AGENTS_TOPIC = "/agents"
GT_TOPIC = "/ground_truth/objects"
TF_TOPIC = "/tf"
MAP_FRAME = "map"

AGENTS_TYPE = "v2x_ahd_msgs/msg/AgentList"
AGENT_INFO_TYPE = "v2x_ahd_msgs/msg/AgentInfo"
CLOUD_TYPE = "sensor_msgs/msg/PointCloud2"
POSE_TYPE = "geometry_msgs/msg/PoseStamped"
TF_TYPE = "tf2_msgs/msg/TFMessage"
DETECTIONS_TYPE = "vision_msgs/msg/Detection3DArray"

AGENT_VEHICLE = 0
AGENT_INFRASTRUCTURE = 1

_POINTS_RE = re.compile(r"^/([A-Za-z0-9_]+)/lidar/points$")
_POSE_RE = re.compile(r"^/([A-Za-z0-9_]+)/pose$")


def sensor_frame(agent: str) -> str:
    return f"{agent}/lidar"


def points_topic(agent: str | AgentInfo) -> str:
    name = agent.name if isinstance(agent, AgentInfo) else agent
    return f"/{name}/lidar/points"


def pose_topic(agent: str | AgentInfo) -> str:
    name = agent.name if isinstance(agent, AgentInfo) else agent
    return f"/{name}/pose"


def detections_topic(ego: str | AgentInfo) -> str:
    name = ego.name if isinstance(ego, AgentInfo) else ego
    return f"/{name}/detections"


def agent_from_topic(topic: str) -> tuple[str, str] | None:
    """'/cav_0/lidar/points' -> ('cav_0', 'points'); '/cav_0/pose' -> ('cav_0', 'pose')."""
    m = _POINTS_RE.match(topic)
    if m:
        return m.group(1), "points"
    m = _POSE_RE.match(topic)
    if m:
        return m.group(1), "pose"
    return None


@dataclass(frozen=True)
class AgentInfo:
    """Plain-Python v2x_ahd_msgs/AgentInfo. Topic and frame names default to the layout's."""

    name: str
    agent_type: int = AGENT_VEHICLE
    sensor_height: float = 1.8
    frame_id: str = ""
    points_topic: str = ""
    pose_topic: str = ""

    def __post_init__(self) -> None:
        if not re.fullmatch(r"[A-Za-z][A-Za-z0-9_]*", self.name):
            raise ValueError(f"agent name {self.name!r} must be a ROS name token (e.g. cav_0)")
        if self.agent_type not in (AGENT_VEHICLE, AGENT_INFRASTRUCTURE):
            raise ValueError(f"agent {self.name}: agent_type {self.agent_type} must be 0 or 1")
        # Frozen dataclass: fill derived defaults through object.__setattr__.
        if not self.frame_id:
            object.__setattr__(self, "frame_id", sensor_frame(self.name))
        if not self.points_topic:
            object.__setattr__(self, "points_topic", points_topic(self.name))
        if not self.pose_topic:
            object.__setattr__(self, "pose_topic", pose_topic(self.name))

    @property
    def is_vehicle(self) -> bool:
        return self.agent_type == AGENT_VEHICLE

    @classmethod
    def from_msg(cls, msg: Any) -> AgentInfo:
        """From an AgentInfo message (rosbags or rclpy) or a dict with the same fields."""
        g = msg.get if isinstance(msg, dict) else (lambda k, d=None: getattr(msg, k, d))
        return cls(name=str(g("name")), agent_type=int(g("agent_type", 0)),
                   sensor_height=round(float(g("sensor_height", 1.8)), 6),
                   frame_id=str(g("frame_id", "")),
                   points_topic=str(g("points_topic", "")), pose_topic=str(g("pose_topic", "")))


# Stamps: the one helper lives in convert/stamps.py (kept importable from here).
ns_to_sec_nanosec = ns_to_stamp


def get_typestore() -> Any:
    """The project's shared rosbags Typestore (from v2x_ahd_ros.msgs, built from msg_schemas/)."""
    from v2x_ahd_ros import msgs  # owned by the interfaces engineer

    return msgs.get_typestore()
