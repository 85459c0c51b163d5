"""Runtime tools: bag player, recorder, launcher and the demo (the only rclpy users besides nodes/).

This module itself imports no ROS: it only builds the process environment every tool and every
launched node shares (FastDDS profile, localhost-only discovery, domain id), because the rmw reads
those variables once, at ``rclpy.init``.
"""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Mapping
from pathlib import Path

__all__ = ["find_fastdds_profile", "repo_root", "ros_environment", "configure_ros_environment"]

log = logging.getLogger(__name__)

# Variables the ros-wheels bootstrapper sets when it re-execs python; a child python of this venv
# may inherit them, but the flag must go so that a child of another venv bootstraps itself.
_BOOTSTRAP_FLAG = "_ROS_WHEELS_BOOTSTRAP_COMPLETE"


def repo_root() -> Path:
    """The source checkout (editable install): the folder holding config/ and bags/."""
    return Path(__file__).resolve().parents[2]


def find_fastdds_profile() -> Path | None:
    """config/fastdds.xml of the checkout, else the copy installed under share/; None if absent."""
    for cand in (repo_root() / "config" / "fastdds.xml",
                 Path(sys.prefix) / "share" / "v2x_ahd_ros" / "config" / "fastdds.xml"):
        if cand.is_file():
            return cand
    return None


def ros_environment(base: Mapping[str, str] | None = None, *, domain_id: int | None = None,
                    for_child: bool = False) -> dict[str, str]:
    """Environment for a ROS process: FastDDS + its profile, localhost discovery, domain id.

    Values already set in ``base`` win (a user's own profile or domain is respected), except
    ``domain_id`` when given explicitly. ``for_child`` drops the bootstrapper's re-exec flag so a
    child python re-execs with its own LD_LIBRARY_PATH (harmless for children of this venv).
    """
    env = dict(os.environ if base is None else base)
    env.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    profile = find_fastdds_profile()
    if profile is not None:
        env.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", str(profile))
        env.setdefault("FASTDDS_DEFAULT_PROFILES_FILE", str(profile))
        # Let the profile's reader/writer memory policy apply (ROS QoS still override the
        # rest): sample buffers are freed after use instead of keeping the largest one.
        env.setdefault("RMW_FASTRTPS_USE_QOS_FROM_XML", "1")
    if domain_id is not None:
        if not 0 <= int(domain_id) <= 232:
            raise ValueError(f"ROS domain id {domain_id} must be in 0..232")
        env["ROS_DOMAIN_ID"] = str(int(domain_id))
    if for_child:
        env.pop(_BOOTSTRAP_FLAG, None)
    return env


def configure_ros_environment(domain_id: int | None = None) -> None:
    """Apply :func:`ros_environment` to this process; call before ``rclpy.init``."""
    env = ros_environment(domain_id=domain_id)
    for key in ("RMW_IMPLEMENTATION", "ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID",
                "FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE",
                "RMW_FASTRTPS_USE_QOS_FROM_XML"):
        if key in env and os.environ.get(key) != env[key]:
            os.environ[key] = env[key]
    if "FASTRTPS_DEFAULT_PROFILES_FILE" not in env:
        log.warning("config/fastdds.xml not found: FastDDS default transports (large best-effort "
                    "messages may be lost)")
