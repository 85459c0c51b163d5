"""Cross-process test harness for the nodes (no launch_testing wheel exists: subprocess instead).

``NodeProcess`` starts ``python -m v2x_ahd_ros.nodes.<node>`` with its own params file, in a
namespace (so several encoders coexist), with the shared ROS environment (FastDDS profile,
localhost discovery, a test-specific domain id) and its output in a log file. ``Probe`` is the
test's own rclpy Context + node + executor; every wait is ``spin_once`` in a deadline loop.
"""

from __future__ import annotations

import atexit
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
import yaml
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node

__all__ = ["NodeProcess", "Probe", "cloud_msg", "diag_values", "pose_msg", "ros_test_env"]

REPO = Path(__file__).resolve().parents[2]


def ros_test_env(domain_id: int) -> dict[str, str]:
    """Environment of every process of a test: FastDDS profile, loopback, its own domain."""
    from v2x_ahd_ros.tools import ros_environment

    env = ros_environment(dict(os.environ), domain_id=domain_id, for_child=True)
    env["RMW_IMPLEMENTATION"] = "rmw_fastrtps_cpp"
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    profile = str(REPO / "config" / "fastdds.xml")
    env["FASTRTPS_DEFAULT_PROFILES_FILE"] = env["FASTDDS_DEFAULT_PROFILES_FILE"] = profile
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH", "")) if p)
    env["PYTHONUNBUFFERED"] = "1"
    env["OMP_NUM_THREADS"] = "1"
    return env


_STARTED: list[subprocess.Popen] = []     # strong references: a dropped NodeProcess counts too


@atexit.register
def _kill_leftovers() -> None:
    # A fixture whose set-up failed never reaches its teardown: its nodes would outlive the test
    # run and load the CPU (and the DDS domain) of whatever runs next.
    for proc in _STARTED:
        if proc.poll() is None:
            proc.kill()


class NodeProcess:
    """One node in a child process; ``stop()`` sends SIGINT and returns the exit status.
    Nodes still running when the test process exits are killed."""

    def __init__(self, node: str, params: dict[str, Any], env: dict[str, str], workdir: Path,
                 namespace: str = "") -> None:
        key = {"encoder": "encoder_node", "fusion": "fusion_node"}[node]
        tag = f"{node}_{namespace.strip('/') or 'root'}"
        if node == "fusion" and "trust_file" not in params and "accept_unsigned" not in params:
            # The shipped config requires signatures. Tests that are not about trust publish
            # hand-made, unsigned messages: they run the fusion node in the (loudly logged) lab
            # mode. Trust tests pass trust_file and leave this off (test_trust_nodes.py).
            params = {**params, "accept_unsigned": True}
        self.params_file = workdir / f"{tag}.yaml"
        self.params_file.write_text(yaml.safe_dump({f"/**/{key}": {"ros__parameters": params}}))
        self.log_path = workdir / f"{tag}.log"
        # The shipped defaults first (so the tests also prove config/nodes.yaml loads), then
        # the test's own values.
        cmd = [sys.executable, "-m", f"v2x_ahd_ros.nodes.{key}", "--ros-args",
               "--params-file", str(REPO / "config" / "nodes.yaml"),
               "--params-file", str(self.params_file)]
        if namespace:
            cmd += ["-r", f"__ns:={namespace}"]
        self._log = open(self.log_path, "w")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(cmd, env=env, cwd=str(REPO), stdout=self._log,
                                     stderr=subprocess.STDOUT)
        _STARTED.append(self.proc)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def log(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(errors="replace")

    def stop(self, timeout: float = 15.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self._log.close()
        return int(self.proc.returncode)


class Probe:
    """The test process's own ROS participant (own Context), with message collection."""

    def __init__(self, domain_id: int, name: str = "probe") -> None:
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = Node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.inbox: dict[str, list[Any]] = {}

    def collect(self, msg_type: type, topic: str, qos: Any = 10) -> list[Any]:
        box = self.inbox.setdefault(topic, [])
        self.node.create_subscription(msg_type, topic, box.append, qos)
        return box

    def spin_until(self, pred: Callable[[], bool], timeout: float, what: str = "",
                   procs: tuple[NodeProcess, ...] = ()) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if pred():
                return
            self.executor.spin_once(timeout_sec=0.02)
            for p in procs:
                if not p.alive():
                    raise AssertionError(f"{p.log_path.name} died while waiting for {what}:\n"
                                         f"{p.log()[-3000:]}")
        if not pred():
            logs = "\n".join(f"--- {p.log_path.name}\n{p.log()[-2000:]}" for p in procs)
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}\n{logs}")

    def spin_for(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.02)

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)


def diag_values(msgs: list[Any], hardware_id: str) -> dict[str, str]:
    """Key/values of the newest DiagnosticStatus with ``hardware_id`` in DiagnosticArrays."""
    for arr in reversed(msgs):
        for st in arr.status:
            if st.hardware_id == hardware_id:
                return {kv.key: kv.value for kv in st.values}
    return {}


def cloud_msg(points: np.ndarray, stamp_ns: int, frame_id: str) -> Any:
    """(N, 4) x, y, z, intensity -> rclpy sensor_msgs/PointCloud2 (float32 fields).

    A thin wrapper over the one builder, :func:`v2x_ahd_ros.convert.pointcloud.cloud_msg`.
    """
    from sensor_msgs.msg import PointCloud2, PointField

    from v2x_ahd_ros.convert.pointcloud import CloudClasses
    from v2x_ahd_ros.convert.pointcloud import cloud_msg as build

    return build(CloudClasses.from_message_classes(PointCloud2, PointField), points, stamp_ns,
                 frame_id)


def pose_msg(T: np.ndarray, stamp_ns: int, frame_id: str = "map") -> Any:
    """4x4 -> geometry_msgs/PoseStamped."""
    from geometry_msgs.msg import PoseStamped

    from v2x_ahd_ros.convert.stamps import set_stamp
    from v2x_ahd_ros.geometry import set_pose

    msg = PoseStamped()
    set_stamp(msg.header.stamp, stamp_ns)
    msg.header.frame_id = frame_id
    set_pose(msg.pose, T)
    return msg
