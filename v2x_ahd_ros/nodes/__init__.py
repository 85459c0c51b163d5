"""ROS 2 nodes: thin adapters between topics and the core objects of ``v2x_ahd_ros.runtime``.

Shared here: parameter declaration from a defaults table, stamp conversion, diagnostics messages,
QoS profiles, and the ``main()`` wrapper (spin, clean shutdown on Ctrl-C / external shutdown).
"""

from __future__ import annotations

import faulthandler
import signal
import sys
from collections.abc import Callable
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.exceptions import ParameterUninitializedException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from v2x_ahd_ros.runtime.diagnostics import Diagnostics

__all__ = ["declare_params", "diagnostic_array", "guarded", "now_ns", "reliable_qos",
           "run_node", "sensor_qos", "stamp_ns"]


def declare_params(node: Node, defaults: dict[str, Any]) -> dict[str, Any]:
    """Declare every parameter with its default (``[]`` declares a string array) -> values."""
    out = {}
    for name, default in defaults.items():
        if isinstance(default, list) and not default:
            # An empty list has no type to infer: declare typed, unset means empty.
            node.declare_parameter(name, Parameter.Type.STRING_ARRAY)
            try:
                value = node.get_parameter(name).value
            except ParameterUninitializedException:
                value = None
            out[name] = list(value) if value is not None else []
        else:
            out[name] = node.declare_parameter(name, default).value
    return out


def guarded(method: Callable[..., None]) -> Callable[..., None]:
    """Callback wrapper: an unexpected exception becomes an ``internal_error`` drop (counted,
    warned with its type and message) instead of ending the node's spin; the node keeps
    serving good input. Expects ``self.diag`` (a Diagnostics)."""
    import functools

    @functools.wraps(method)
    # Also used on timers: a failing diagnostics or discovery tick must not end the spin either.
    def wrapper(self: Any, *args: Any) -> None:
        try:
            method(self, *args)
        except Exception as exc:  # noqa: BLE001 - the node must survive any single input
            self.diag.drop("internal_error", f"{method.__name__}: {type(exc).__name__}: {exc}")

    return wrapper


def stamp_ns(stamp: Any) -> int:
    """``builtin_interfaces/Time`` -> int nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def now_ns(node: Node) -> int:
    """The node clock (sim time under ``use_sim_time``) in int nanoseconds."""
    return int(node.get_clock().now().nanoseconds)


def sensor_qos(depth: int = 1) -> QoSProfile:
    """Sensor-data QoS (best effort, keep last ``depth``): a busy node gets the newest sweep."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=max(1, int(depth)),
                      reliability=ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.VOLATILE)


def reliable_qos(depth: int = 10) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=max(1, int(depth)),
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def diagnostic_array(node: Node, diag: Diagnostics, hardware_id: str,
                     extra: dict[str, str] | None = None) -> DiagnosticArray:
    """One DiagnosticStatus named ``<node name>: <diag name>`` with the drop counters."""
    st = diag.status(hardware_id)
    msg = DiagnosticArray()
    msg.header.stamp = node.get_clock().now().to_msg()
    s = DiagnosticStatus(level=bytes([st.level]), name=f"{node.get_name()}: {st.name}",
                         message=st.message, hardware_id=st.hardware_id)
    values = dict(st.values)
    values.update(extra or {})
    s.values = [KeyValue(key=k, value=v) for k, v in values.items()]
    msg.status = [s]
    return msg


def run_node(factory: Callable[[], Node], args: list[str] | None = None) -> int:
    """rclpy.init, build the node, spin until Ctrl-C / shutdown, clean up; exit status.

    0 after an orderly stop, 2 when the node could not be built (bad parameters, checkpoint).
    """
    # A node that hangs on shutdown gets SIGUSR1 from the launcher before SIGKILL: the
    # tracebacks of all its threads then show in its log, where it hung.
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    rclpy.init(args=args)
    node = None
    code = 0
    try:
        node = factory()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ValueError, RuntimeError, FileNotFoundError) as exc:
        if node is None:      # construction failed: say why, exit non-zero
            print(f"[{factory.__name__}] cannot start: {exc}", file=sys.stderr, flush=True)
            code = 2
        else:
            raise
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return code
