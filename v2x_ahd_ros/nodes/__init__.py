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
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from v2x_ahd_ros.runtime.diagnostics import Diagnostics

__all__ = ["ManagedNode", "declare_params", "declare_schema", "descriptor_of",
           "diagnostic_array", "guarded", "now_ns", "reliable_qos", "run_node", "sensor_qos",
           "stamp_ns", "watch_params"]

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


class ManagedNode(LifecycleNode):
    """A lifecycle (managed) node around a runtime core; subclasses fill in the resources.

    Parameters are declared (with descriptors, from ``schema``) in the constructor, as ROS 2
    managed nodes do. The transitions:

    * configure: :meth:`build` (load the checkpoint, make the core, the publishers,
      subscriptions and timers); an exception is logged and fails the transition, leaving the
      node unconfigured with nothing half-built;
    * activate / deactivate: inputs are processed and outputs published only while active
      (lifecycle publishers; callbacks also check :attr:`active`); inputs seen while inactive
      are counted as ``count/ignored_inactive``;
    * cleanup / shutdown / error: :meth:`release` (destroy what ``build`` made, drop the model).

    ``autostart`` (a parameter) runs configure + activate in the constructor, for plain use; a
    failing configure then stops the node (``run_node`` exits 2 with the reason).
    """

    schema: type = type(None)         # the runtime/params.py dataclass of the node
    node_name: str = "node"
    label: str = "node"

    def __init__(self, name: str | None = None) -> None:
        super().__init__(name or self.node_name)
        self.values = declare_schema(self, self.schema)
        self.active = False
        self.configured = False
        self._made: list[Any] = []            # entities built by configure, released by cleanup
        self.config_error = ""
        self.setup()
        if getattr(self.values, "autostart", False):
            if self.trigger_configure() != TransitionCallbackReturn.SUCCESS:
                raise RuntimeError(f"configure failed: {self.config_error}")
            self.trigger_activate()

    # -- for subclasses -------------------------------------------------------------------------
    def setup(self) -> None:
        """Constructor work after the parameters are declared (validation, diagnostics)."""

    def build(self) -> str:
        """Create the resources; returns a one-line description for the log."""
        raise NotImplementedError

    def release(self) -> None:
        """Destroy what :meth:`build` created (called on cleanup, shutdown, error, failure)."""
        for ent in reversed(self._made):
            kind, obj = ent
            if kind == "pub":
                self.destroy_lifecycle_publisher(obj)
            elif kind == "sub":
                self.destroy_subscription(obj)
            elif kind == "timer":
                self.destroy_timer(obj)
            elif kind == "client":
                self.destroy_client(obj)
        self._made = []
        self.configured = False

    def destroy_node(self) -> None:
        """Release first: a subclass's worker thread polls the node's clock and publishes, so
        it is stopped before rclpy destroys the clock and publishers under it (run_node
        destroys the node without a shutdown transition)."""
        self.active = False
        self.release()
        super().destroy_node()

    def publisher(self, msg_type: type, topic: str, qos: Any) -> Any:
        pub = self.create_lifecycle_publisher(msg_type, topic, qos)
        self._made.append(("pub", pub))
        return pub

    def subscription(self, msg_type: type, topic: str, callback: Callable[[Any], None],
                     qos: Any, **kw: Any) -> Any:
        sub = self.create_subscription(msg_type, topic, callback, qos, **kw)
        self._made.append(("sub", sub))
        return sub

    def timer(self, period_s: float, callback: Callable[[], None]) -> Any:
        t = self.create_timer(period_s, callback)
        self._made.append(("timer", t))
        return t

    # -- transitions ----------------------------------------------------------------------------
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            what = self.build()
        except Exception as exc:  # noqa: BLE001 - any failure fails the transition, logged
            self.config_error = f"{type(exc).__name__}: {exc}"
            self.get_logger().error(f"{self.label}: configure failed: {self.config_error}")
            self.release()
            return TransitionCallbackReturn.FAILURE
        self.configured = True
        self.get_logger().info(f"{self.label}: configured ({what})")
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        ret = super().on_activate(state)        # enables the lifecycle publishers
        self.active = ret == TransitionCallbackReturn.SUCCESS
        self.get_logger().info(f"{self.label}: activated")
        return ret

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.active = False
        ret = super().on_deactivate(state)
        self.get_logger().info(f"{self.label}: deactivated")
        return ret

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.release()
        self.get_logger().info(f"{self.label}: cleaned up")
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.active = False
        self.release()
        self.get_logger().info(f"{self.label}: shut down")
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.active = False
        self.release()
        self.get_logger().error(f"{self.label}: error in a transition; resources released")
        return TransitionCallbackReturn.SUCCESS

    def inactive_input(self) -> bool:
        """True (and counted) when an input arrives while the node is not active."""
        if self.active:
            return False
        self.diag.count("ignored_inactive")
        return True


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
    """``builtin_interfaces/Time`` -> int nanoseconds (:func:`convert.stamps.stamp_to_ns`)."""
    from v2x_ahd_ros.convert.stamps import stamp_to_ns

    return stamp_to_ns(stamp)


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

    0 after an orderly stop (however the shutdown races rclpy's executor), 2 when the node could
    not be built (bad parameters, checkpoint); an error while the context is still up propagates.
    """
    # A node that hangs on shutdown gets SIGUSR1 from the launcher before SIGKILL: the
    # tracebacks of all its threads then show in its log, where it hung.
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    # A crash in C (rcl, the middleware, torch) prints every thread's Python stack to the log.
    faulthandler.enable(all_threads=True)
    rclpy.init(args=args)
    node = None
    code = 0
    try:
        node = factory()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception as exc:
        if node is None and isinstance(exc, (ValueError, RuntimeError, FileNotFoundError)):
            print(f"[{factory.__name__}] cannot start: {exc}", file=sys.stderr, flush=True)
            code = 2      # construction failed (bad parameters, checkpoint): say why
        elif rclpy.ok():
            raise
        else:
            # rclpy's signal handler shuts the context down from another thread, so a SIGINT
            # or SIGTERM landing while the executor builds its wait set surfaces as RCLError
            # "context is not valid" (or an AttributeError on the guard it just released)
            # instead of ExternalShutdownException (ros2/ros2cli#854). After a shutdown that
            # is an orderly stop, said in one line; with the context still up it propagates.
            print(f"[{factory.__name__}] stopped; rclpy raised during shutdown: {exc!r}",
                  file=sys.stderr, flush=True)
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return code
