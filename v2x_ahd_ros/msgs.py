"""Interface definitions: the .msg texts of msg_schemas/ and a rosbags typestore built from them.

The .msg files are the single source of truth: rosidl builds them into ROS types (make venv or
colcon), and this module registers the very same text with rosbags, so bags written without ROS
carry the same type hashes as live topics (test/test_interfaces.py proves it). No rclpy import.

    from v2x_ahd_ros.msgs import get_typestore, COOPERATIVE_FEATURE
    ts = get_typestore()
    Feature = ts.types[COOPERATIVE_FEATURE]
"""

from __future__ import annotations

import functools
import os
import sys
from pathlib import Path

from rosbags.typesys import Stores, get_types_from_msg
from rosbags.typesys import get_typestore as _rosbags_typestore
from rosbags.typesys.store import Typestore

PACKAGE = "v2x_ahd_ros"

# Type names (rosbags / ROS 2 "pkg/msg/Name" form).
COOPERATIVE_FEATURE = "v2x_ahd_msgs/msg/CooperativeFeature"
BEV_GRID = "v2x_ahd_msgs/msg/BevGrid"
AGENT_INFO = "v2x_ahd_msgs/msg/AgentInfo"
AGENT_LIST = "v2x_ahd_msgs/msg/AgentList"
DETECTION3D_ARRAY = "vision_msgs/msg/Detection3DArray"
DETECTION3D = "vision_msgs/msg/Detection3D"
BOUNDING_BOX3D = "vision_msgs/msg/BoundingBox3D"
OBJECT_HYPOTHESIS = "vision_msgs/msg/ObjectHypothesis"
OBJECT_HYPOTHESIS_WITH_POSE = "vision_msgs/msg/ObjectHypothesisWithPose"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
POINT_CLOUD2 = "sensor_msgs/msg/PointCloud2"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"

# Constants of the messages (same values as the .msg files; plain ints for code without ROS).
AGENT_VEHICLE = 0
AGENT_INFRASTRUCTURE = 1
DTYPE_FLOAT16 = 1
DTYPE_FLOAT32 = 2
ENCODING_DENSE = 0
ENCODING_SPARSE_COO = 1

# Interface packages whose .msg text lives in msg_schemas/ (all of them are registered).
SCHEMA_PACKAGES = ("v2x_ahd_msgs", "vision_msgs", "tf2_msgs")


class SchemaNotFoundError(FileNotFoundError):
    """No msg_schemas directory with the expected packages was found."""


def _candidate_dirs() -> list[Path]:
    here = Path(__file__).resolve().parent
    candidates = [here.parent / "msg_schemas"]  # source checkout / editable install
    # Installed data files: <prefix>/lib/pythonX.Y/site-packages/v2x_ahd_ros -> <prefix>/share.
    if len(here.parents) > 3:
        candidates.append(here.parents[3] / "share" / PACKAGE / "msg_schemas")
    candidates.append(Path(sys.prefix) / "share" / PACKAGE / "msg_schemas")
    for prefix in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        if prefix:
            candidates.append(Path(prefix) / "share" / PACKAGE / "msg_schemas")
    return candidates


@functools.lru_cache(maxsize=1)
def schema_dir() -> Path:
    """Directory holding ``<package>/msg/*.msg`` for every package in SCHEMA_PACKAGES.

    The environment variable V2X_AHD_MSG_SCHEMAS overrides the search.
    """
    override = os.environ.get("V2X_AHD_MSG_SCHEMAS")
    candidates = [Path(override)] if override else _candidate_dirs()
    for cand in candidates:
        if all((cand / pkg / "msg").is_dir() for pkg in SCHEMA_PACKAGES):
            return cand
    tried = ", ".join(str(c) for c in candidates)
    raise SchemaNotFoundError(
        f"msg_schemas not found (need {', '.join(SCHEMA_PACKAGES)}/msg/*.msg); tried: {tried}"
    )


def msg_texts(packages: tuple[str, ...] = SCHEMA_PACKAGES) -> dict[str, str]:
    """Map ``pkg/msg/Name`` -> .msg text for the given packages of msg_schemas/."""
    root = schema_dir()
    texts: dict[str, str] = {}
    for pkg in packages:
        files = sorted((root / pkg / "msg").glob("*.msg"))
        if not files:
            raise SchemaNotFoundError(f"{root / pkg / 'msg'}: no .msg files")
        for path in files:
            texts[f"{pkg}/msg/{path.stem}"] = path.read_text(encoding="utf-8")
    return texts


def register_types(typestore: Typestore) -> None:
    """Register every type of msg_schemas/ with ``typestore`` (idempotent)."""
    types: dict = {}
    for name, text in msg_texts().items():
        types.update(get_types_from_msg(text, name))
    typestore.register(types)


@functools.lru_cache(maxsize=1)
def get_typestore() -> Typestore:
    """A rosbags ROS 2 Jazzy typestore with v2x_ahd_msgs, vision_msgs and tf2_msgs registered.

    Shared (cached): do not register conflicting types into it; build your own with
    ``register_types(rosbags.typesys.get_typestore(Stores.ROS2_JAZZY))`` if you need to.
    """
    store = _rosbags_typestore(Stores.ROS2_JAZZY)
    register_types(store)
    return store


def fastdds_profile_path() -> Path:
    """The FastDDS participant profile (config/fastdds.xml) for FASTRTPS_DEFAULT_PROFILES_FILE.

    Shared memory (32 MB segment, 4 MB messages) + UDPv4 on 127.0.0.1: large messages
    (point clouds, BEV features) get lost with the default transports.
    """
    here = Path(__file__).resolve().parent
    candidates = [here.parent / "config" / "fastdds.xml"]
    if len(here.parents) > 3:
        candidates.append(here.parents[3] / "share" / PACKAGE / "config" / "fastdds.xml")
    candidates.append(Path(sys.prefix) / "share" / PACKAGE / "config" / "fastdds.xml")
    for cand in candidates:
        if cand.is_file():
            return cand
    raise FileNotFoundError(
        "FastDDS profile not found; tried: " + ", ".join(str(c) for c in candidates)
    )
