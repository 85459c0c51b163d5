"""ROS 2 nodes: thin adapters between topics and the core objects of ``v2x_ahd_ros.runtime``.

Shared here: parameter declaration from the schema (``runtime/params.py``: one
``ParameterDescriptor`` per parameter, run-time changes of the changeable ones), stamp
conversion, diagnostics messages, QoS profiles, and the ``main()`` wrapper (spin, clean shutdown
on Ctrl-C / external shutdown; lifecycle nodes too).
"""

from __future__ import annotations

import faulthandler
import signal
import sys
from collections.abc import Callable
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.exceptions import (
    InvalidParameterTypeException,
    InvalidParameterValueException,
    ParameterUninitializedException,
)
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from v2x_ahd_ros.runtime.diagnostics import Diagnostics

__all__ = ["declare_params", "declare_schema", "descriptor_of", "diagnostic_array", "guarded",
           "now_ns", "reliable_qos", "run_node", "sensor_qos", "stamp_ns", "watch_params"]

_ROS_TYPES = {"bool": Parameter.Type.BOOL, "integer": Parameter.Type.INTEGER,
              "double": Parameter.Type.DOUBLE, "string": Parameter.Type.STRING,
              "string_array": Parameter.Type.STRING_ARRAY}


def descriptor_of(spec: Any) -> ParameterDescriptor:
    """A ``runtime.params.ParamSpec`` -> ``ParameterDescriptor`` (type, description,
    read-only, range, allowed values as ``additional_constraints``)."""
    d = ParameterDescriptor(name=spec.name, type=_ROS_TYPES[spec.type].value,
                            description=spec.description.replace("`", ""),
                            read_only=bool(spec.read_only))
    if spec.range is not None:
        lo, hi = spec.range
        if spec.type == "integer":
            d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
        elif spec.type == "double":
            d.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi),
                                                         step=0.0)]
    if spec.choices:
        d.additional_constraints = "one of: " + ", ".join(spec.choices)
    return d


def declare_schema(node: Node, cls: type) -> Any:
    """Declare every parameter of a schema dataclass (``runtime/params.py``) with its
    descriptor; returns an instance of ``cls`` holding the values (overrides applied).

    Every bad value (type, range, allowed values) is collected and raised as one ValueError
    naming them all, so a node refuses to start with a clear message instead of a traceback.
    """
    from v2x_ahd_ros.runtime.params import check_value, schema

    values: dict[str, Any] = {}
    errors: list[str] = []
    for spec in schema(cls):
        desc = descriptor_of(spec)
        try:
            if spec.type == "string_array":
                # An empty list has no type to infer: declare typed; unset means the default.
                node.declare_parameter(spec.name, Parameter.Type.STRING_ARRAY, desc)
                try:
                    v = node.get_parameter(spec.name).value
                except ParameterUninitializedException:
                    v = None
                # rcl cannot load an empty YAML list, so files write [""]: "" means empty.
                value: Any = [x for x in (v if v is not None else spec.default) if x]
            else:
                value = node.declare_parameter(spec.name, spec.default, desc).value
        except InvalidParameterTypeException as exc:
            hint = " (write doubles with a decimal point)" if spec.type == "double" else ""
            errors.append(f"{spec.name}: {exc}{hint}")
            continue
        except InvalidParameterValueException as exc:
            errors.append(f"{spec.name}: {exc}")
            continue
        err = check_value(spec, value)
        if err:
            errors.append(err)
        values[spec.name] = value
    if errors:
        raise ValueError("bad parameters: " + "; ".join(errors))
    return cls(**values)


def watch_params(node: Node, cls: type, values: Any,
                 apply: Callable[[str, Any], None] | None = None) -> None:
    """Run-time changes: rclpy itself refuses read-only parameters, wrong types and values out
    of range (descriptors); here the allowed values are checked too, then each accepted change
    is written to ``values`` (the schema instance) and handed to ``apply(name, value)``."""
    from v2x_ahd_ros.runtime.params import check_value, schema

    specs = {s.name: s for s in schema(cls)}

    def on_set(params: list[Parameter]) -> SetParametersResult:
        for p in params:
            spec = specs.get(p.name)
            if spec is None:
                continue
            err = check_value(spec, p.value)
            if err:
                return SetParametersResult(successful=False, reason=err)
        return SetParametersResult(successful=True)

    def post_set(params: list[Parameter]) -> None:
        for p in params:
            if p.name in specs:
                setattr(values, p.name, p.value)
                if apply is not None:
                    apply(p.name, p.value)
                node.get_logger().info(f"parameter {p.name} set to {p.value!r}")

    node.add_on_set_parameters_callback(on_set)
    node.add_post_set_parameters_callback(post_set)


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
