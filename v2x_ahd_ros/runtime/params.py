"""The nodes' ROS parameters: one schema, from which everything else is generated (no rclpy).

Each node has one dataclass here (:class:`EncoderNodeParams`, :class:`FusionNodeParams`) whose
fields are its parameters. A field carries its metadata (description, read-only, range, allowed
values); a parameter that a runtime core also has takes its default from the core's dataclass
(:func:`core_param`), so every default lives in one place. From the schema:

* the node declares each parameter with a ``ParameterDescriptor`` (``nodes.declare_schema``):
  type, description, read-only, ``FloatingPointRange`` / ``IntegerRange``, allowed values;
* ``config/nodes.yaml`` is generated (:func:`params_yaml`), and the parameter tables of
  ``docs/nodes.md`` too (:func:`markdown_table`), between ``<!-- params:<node> -->`` markers:
  ``python -m v2x_ahd_ros.runtime.params --write`` rewrites both, ``--check`` exits 1 if they
  differ (a test runs the check);
* :func:`check_params_file` checks any params file (a user's own too) against the schema:
  unknown nodes and keys, wrong types, values outside the range or the allowed values.

Read-only: a change at run time would be unsafe or ignored (identity, model, topics, QoS,
timers; keys and trust settings, loaded at configure). The others are applied by the node's
parameter callback to its core at once.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import sys
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from v2x_ahd_ros.runtime.encoder_core import EncoderParams
from v2x_ahd_ros.runtime.fusion_core import FusionParams
from v2x_ahd_ros.security.gate import TrustParams
from v2x_ahd_ros.security.plausibility import MAX_POSITION_M
from v2x_ahd_ros.strategy import available_strategies

__all__ = ["BUILTIN_PARAMS", "EncoderNodeParams", "FusionNodeParams", "ParamSpec", "SCHEMAS",
           "check_params_file", "check_value", "check_values", "core_param", "markdown_table",
           "footprint_of", "param", "params_yaml", "schema", "write_generated"]

REPO = Path(__file__).resolve().parents[2]
# Declared by rclpy itself on every node; allowed in any params file.
BUILTIN_PARAMS = frozenset({"use_sim_time", "start_type_description_service"})


@dataclass(frozen=True)
class ParamSpec:
    """One parameter, as the node declares it and the docs show it."""

    name: str
    type: str                               # bool | integer | double | string | string_array
    default: Any
    description: str
    read_only: bool = True
    range: tuple[float, float] | None = None   # inclusive [min, max] (integer or double)
    choices: tuple[str, ...] = ()
    required: bool = False                  # the default ("") must be replaced
    core_field: str = ""                    # the runtime core's field it sets (tunables)


def param(default: Any, description: str, *, read_only: bool = True,
          range: tuple[float, float] | None = None, choices: tuple[str, ...] = (),  # noqa: A002
          required: bool = False) -> Any:
    """A schema field: its default and metadata (see :class:`ParamSpec`)."""
    meta = {"description": description, "read_only": read_only, "range": range,
            "choices": tuple(choices), "required": required, "core_field": ""}
    if isinstance(default, (list, tuple)):
        return field(default_factory=lambda d=tuple(default): list(d), metadata=meta)
    return field(default=default, metadata=meta)


def core_param(core: type, name: str, description: str, *, read_only: bool = True,
               range: tuple[float, float] | None = None,  # noqa: A002
               choices: tuple[str, ...] = ()) -> Any:
    """A field whose default is the runtime core's (``core`` dataclass, field ``name``); a
    tunable one (``read_only=False``) is written to ``core.p.<name>`` on a run-time change."""
    f = {x.name: x for x in dataclasses.fields(core)}.get(name)
    if f is None or f.default is dataclasses.MISSING:
        raise TypeError(f"{core.__name__} has no field '{name}' with a default")
    meta = {"description": description, "read_only": read_only, "range": range,
            "choices": tuple(choices), "required": False, "core_field": name}
    if isinstance(f.default, tuple):          # a core tuple is a ROS string array
        return field(default_factory=lambda d=f.default: list(d), metadata=meta)
    return field(default=f.default, metadata=meta)


# The cooperation strategies (strategy/ registry): a new strategy is a new allowed mode.
MODES = tuple(available_strategies())
_DEVICE = "`auto` (CUDA when available) | `cpu` | `cuda` | `cuda:N`"
_PERIOD = (0.001, 3600.0)
_DEPTH = (1, 10000)
_POSITION = (1.0, 1e12)
# The fusion node's trust gate (security/gate.py) owns the trust defaults.
_TRUST = TrustParams()


# The agent's own car (both nodes: the ego's fusion, and each agent's own boxes in late mode).
_OWN_CAR = {
    "footprint_length": ("m, this agent's own car for the ego-footprint filter (a box on it is "
                         "dropped, `on_ego_footprint`); 0: the checkpoint's "
                         "`head.ego_footprint_lw`", (0.0, 50.0)),
    "footprint_width": ("m, see `footprint_length`", (0.0, 10.0)),
    "footprint_center_x": ("m, the car's centre ahead of the sensor (with `footprint_length` "
                           "> 0)", (-25.0, 25.0)),
    "footprint_center_y": ("m, the car's centre left of the sensor", (-5.0, 5.0)),
}


def _own_car(name: str) -> Any:
    description, rng = _OWN_CAR[name]
    return param(0.0, description, range=rng)


@dataclass
class EncoderNodeParams:
    """``encoder_node``: one per vehicle / roadside unit (docs/nodes.md)."""

    agent_id: str = param("", "agent name, e.g. `cav_0`, `rsu_0`", required=True)
    autostart: bool = param(True, "managed node: configure and activate itself at start (plain "
                                  "use); false: wait in unconfigured for a lifecycle manager "
                                  "(what v2x-ahd-launch does by default)")
    agent_type: int = core_param(EncoderParams, "agent_type",
                                 "0 vehicle, 1 infrastructure (goes into the feature message)",
                                 range=(0, 1))
    sensor_height: float = core_param(
        EncoderParams, "sensor_height", "m above ground; points get `z += sensor_height - "
        "ref_sensor_height` before the model", range=(0.0, 100.0))
    mode: str = core_param(EncoderParams, "mode", "cooperation strategy: what the agent shares "
                           "(docs/nodes.md, fusion modes)", choices=MODES)
    checkpoint: str = param("", "`v2x_ahd/1` checkpoint; required unless `mode: early`")
    device: str = param("auto", f"torch device: {_DEVICE}")
    threads: int = param(1, "torch CPU threads (0: torch default); with several nodes on a few "
                            "cores, 1 each avoids contention", range=(0, 256))
    footprint_length: float = _own_car("footprint_length")
    footprint_width: float = _own_car("footprint_width")
    footprint_center_x: float = _own_car("footprint_center_x")
    footprint_center_y: float = _own_car("footprint_center_y")
    points_topic: str = param("", "cloud topic (empty: `/<agent>/lidar/points`)")
    pose_source: str = param("pose", "`pose`: PoseStamped on `pose_topic`; `tf`: the chain "
                                     "`world_frame` -> `sensor_frame` from /tf + /tf_static at "
                                     "the cloud's stamp", choices=("pose", "tf"))
    pose_topic: str = param("", "pose topic, `pose_source: pose` (empty: `/<agent>/pose`)")
    tf_topic: str = param("/tf", "dynamic transforms (volatile), `pose_source: tf`")
    tf_static_topic: str = param("/tf_static", "static transforms (transient local, never "
                                               "expire), `pose_source: tf`")
    tf_cache_s: float = param(10.0, "how long dynamic transforms are kept behind the newest "
                                    "one of their edge", range=(0.1, 3600.0))
    tf_max_extrapolation_s: float = param(
        0.0, "a cloud stamp this far outside the stored span of an edge uses the nearest "
             "transform (0: interpolation only, as tf2)", range=(0.0, 10.0))
    sensor_frame: str = core_param(EncoderParams, "frame_id", "the cloud's frame (empty: "
                                   "`<agent>/lidar`); with `tf`, the chain's child end")
    world_frame: str = core_param(EncoderParams, "world_frame_id", "frame the poses are in; with "
                                  "`tf`, the chain's root end")
    feature_topic: str = param("", "intermediate output (empty: `/<agent>/feature`)")
    detections_topic: str = param("", "late output (empty: `/<agent>/detections_local`)")
    shared_points_topic: str = param("", "early output (empty: `/<agent>/shared_points`)")
    shared_pose_topic: str = param("", "late, early: matched pose (empty: "
                                       "`/<agent>/shared_pose`)")
    qos_depth: int = param(32, "cloud subscription: sensor-data QoS, keep last N (a flood of "
                               "bad clouds must not push good sweeps out while one is encoded; "
                               "the middleware may hold up to N samples of the largest size)",
                           range=_DEPTH)
    pose_qos_depth: int = param(50, "pose / tf subscriptions, keep last N", range=_DEPTH)
    out_qos_depth: int = param(5, "outputs: reliable, keep last N", range=_DEPTH)
    max_points: int = core_param(EncoderParams, "max_points", "larger clouds are subsampled "
                                 "deterministically to this many (from the raw buffer, "
                                 "before conversion)", read_only=False, range=(1, 10_000_000))
    max_cloud_bytes: int = param(64_000_000, "clouds with more data bytes are refused unread "
                                             "(`cloud_too_large`; 0: no limit)",
                                 range=(0, 2**62))
    max_queued_clouds: int = param(2, "converted clouds waiting for the model (worker thread); "
                                      "more: the oldest is dropped (`queue_overflow`)",
                                   range=(1, 1000))
    pose_tolerance_s: float = core_param(EncoderParams, "pose_tolerance_s", "the nearest pose "
                                         "within this of the cloud stamp matches",
                                         read_only=False, range=(0.0, 10.0))
    pose_wait_s: float = core_param(EncoderParams, "pose_wait_s", "a cloud waits this long for "
                                    "its pose, then: drop `missing_pose`", read_only=False,
                                    range=(0.0, 60.0))
    future_tolerance_s: float = core_param(EncoderParams, "future_tolerance_s", "stamps further "
                                           "ahead of the node clock are dropped (< 0 disables)",
                                           read_only=False, range=(-1.0, 3600.0))
    clock_jump_s: float = core_param(EncoderParams, "clock_jump_s", "s; a stamp this far behind "
                                     "the last sweep is a clock jump (bag loop, restarted "
                                     "simulator): state reset, counted `clock_jump_back` (< 0: "
                                     "never)", read_only=False, range=(-1.0, 3600.0))
    max_pose_jump_m: float = core_param(EncoderParams, "max_pose_jump_m", "m; a pose this far "
                                        "from the constant-velocity prediction: that sweep is not "
                                        "shared (`pose_jump`; < 0: no check)", read_only=False,
                                        range=(-1.0, 1e6))
    poll_period_s: float = param(0.05, "worker poll that expires clouds still waiting for a "
                                       "pose", range=_PERIOD)
    malloc_trim_period_s: float = param(10.0, "s; the worker returns freed heap memory to the "
                                               "OS this often (glibc `malloc_trim`; bounds "
                                               "resident memory under large clouds; 0: never)",
                                        range=(0.0, 3600.0))
    diagnostics_period_s: float = param(1.0, "`/diagnostics` period", range=_PERIOD)
    warn_period_s: float = param(2.0, "warning throttle: one warning per drop reason per period",
                                 range=(0.0, 3600.0))
    signing_key: str = param("", "Ed25519 private key of this agent (`v2x-ahd-keys generate "
                                 "AGENT`; file mode 0600, a looser one fails configure); empty: "
                                 "publish UNSIGNED (logged as an error), which fusion nodes "
                                 "requiring signatures refuse")
    max_position_m: float = param(MAX_POSITION_M, "m; a pose (topic or tf chain) farther from "
                                                  "the map origin is refused (`position_bound`); "
                                                  "quaternions off unit norm by > 1e-3 are "
                                                  "refused, never normalized", range=_POSITION)


@dataclass
class FusionNodeParams:
    """``fusion_node``: on each ego (docs/nodes.md)."""

    ego_id: str = param("", "ego agent, e.g. `cav_0`", required=True)
    mode: str = core_param(FusionParams, "mode", "cooperation strategy; must match the "
                           "encoders'", choices=MODES)
    autostart: bool = param(True, "managed node: configure and activate itself at start (plain "
                                  "use); false: wait in unconfigured for a lifecycle manager "
                                  "(what v2x-ahd-launch does by default)")
    checkpoint: str = param("", "`v2x_ahd/1` checkpoint, required in every mode (model; grid and "
                                "head thresholds in late mode)", required=True)
    device: str = param("auto", f"torch device: {_DEVICE}")
    threads: int = param(1, "torch CPU threads (0: torch default)", range=(0, 256))
    footprint_length: float = _own_car("footprint_length")
    footprint_width: float = _own_car("footprint_width")
    footprint_center_x: float = _own_car("footprint_center_x")
    footprint_center_y: float = _own_car("footprint_center_y")
    agents: list[str] = core_param(FusionParams, "agents", "expected agents (ego included or "
                                   "not); empty = the trust file's agents (with "
                                   "`accept_unsigned` and no trust file: every agent whose "
                                   "topic is discovered)")
    discovery_period_s: float = param(1.0, "topic discovery period", range=_PERIOD)
    wait_s: float = core_param(FusionParams, "wait_s", "wait this long after the ego's own "
                               "input for the others", read_only=False, range=(0.0, 60.0))
    max_age_s: float = core_param(FusionParams, "max_age_s", "others' stamps further than this "
                                  "from the ego sweep are stale", read_only=False,
                                  range=(0.0, 60.0))
    comm_range: float = core_param(FusionParams, "comm_range", "m, planar distance between the "
                                   "sensor poses", read_only=False, range=(0.0, 10000.0))
    max_agents: int = core_param(FusionParams, "max_agents", "ego included; the nearest are kept",
                                 read_only=False, range=(1, 64))
    future_tolerance_s: float = core_param(FusionParams, "future_tolerance_s", "stamps further "
                                           "ahead of the node clock are dropped (< 0 disables)",
                                           read_only=False, range=(-1.0, 3600.0))
    ego_sensor_height: float = core_param(FusionParams, "ego_sensor_height", "late / early modes "
                                          "(intermediate reads it from the ego's feature)",
                                          range=(0.0, 100.0))
    detections_topic: str = param("", "output (empty: `/<ego>/detections`)")
    markers_topic: str = param("", "output (empty: `/<ego>/markers`)")
    marker_lifetime_s: float = param(0.3, "lifetime of every marker, on the viewer's clock from "
                                          "its arrival (bag time when played from a bag); cover "
                                          "the sweep period (the demo uses 3 periods)",
                                     read_only=False, range=(0.001, 3600.0))
    max_discovered_topics: int = param(16, "subscriptions discovery may create (ego included); "
                                           "more: refused, counted once each (`discovery_cap`)",
                                       range=(1, 10000))
    clock_jump_s: float = core_param(FusionParams, "clock_jump_s", "s; an ego stamp this far "
                                     "back is a clock jump: state reset, counted "
                                     "`clock_jump_back` (< 0: never)", read_only=False,
                                     range=(-1.0, 3600.0))
    qos_depth: int = param(30, "per agent topic, reliable keep last N (losses: `dds_lost`)",
                           range=_DEPTH)
    max_lag_s: float = core_param(FusionParams, "max_lag_s", "s; frames are fused oldest first "
                                  "once the worker has taken every waiting message; a due frame "
                                  "this much older than the newest due one is dropped (`behind`): "
                                  "a node slower than its input fuses recent sweeps, not a "
                                  "backlog", read_only=False, range=(0.0, 3600.0))
    poll_period_s: float = param(0.01, "worker poll that fires frames whose window has passed",
                                 range=_PERIOD)
    malloc_trim_period_s: float = param(10.0, "s; the worker returns freed heap memory to the "
                                               "OS this often (glibc `malloc_trim`; 0: never)",
                                        range=(0.0, 3600.0))
    diagnostics_period_s: float = param(1.0, "`/diagnostics` period", range=_PERIOD)
    warn_period_s: float = param(2.0, "warning throttle: one warning per drop reason per period",
                                 range=(0.0, 3600.0))
    # Trust (security/gate.py, docs/nodes.md "Trust"): signatures are required by default.
    trust_file: str = param(_TRUST.trust_file, "allowlist of agent keys (`keys/trust.yaml` of "
                            "`v2x-ahd-keys --dir keys generate cav_0 ...`; v2x-ahd-launch and "
                            "the demo make it); required (configure fails without it) unless "
                            "`accept_unsigned`")
    accept_unsigned: bool = param(_TRUST.accept_unsigned, "lab mode only: believe unsigned "
                                  "input (logged as an error at configure, counted "
                                  "`unsigned_accepted`)")
    replay_window_s: float = param(_TRUST.replay_window_s, "a stamp this far behind the agent's "
                                   "newest accepted one is `stale`", range=(0.0, 3600.0))
    clock_window_s: float = param(_TRUST.clock_window_s, "a stamp this far behind the node clock "
                                  "is `stale` (< 0: off, for replayed bags; set e.g. 1.0 on live "
                                  "sensors)", range=(-1.0, 3600.0))
    max_position_m: float = param(_TRUST.max_position_m, "m; a shared pose farther from the map "
                                  "origin is refused (`position_bound`)", range=_POSITION)


def footprint_of(values: Any) -> tuple[float, float, float, float] | None:
    """(length, width, centre x, centre y) of a node's ``footprint_*`` parameters, or None when
    ``footprint_length`` is 0 (the checkpoint's footprint stays). A length without a width is
    refused: half a car is not a footprint."""
    length, width = float(values.footprint_length), float(values.footprint_width)
    if length <= 0:
        return None
    if width <= 0:
        raise ValueError(f"footprint_width must be > 0 with footprint_length {length:g}")
    return length, width, float(values.footprint_center_x), float(values.footprint_center_y)


SCHEMAS: dict[str, type] = {"encoder_node": EncoderNodeParams, "fusion_node": FusionNodeParams}
_TYPES = {bool: "bool", int: "integer", float: "double", str: "string"}


def _type_name(tp: Any) -> str:
    if tp in _TYPES:
        return _TYPES[tp]
    if typing.get_origin(tp) in (list, tuple) and typing.get_args(tp)[:1] == (str,):
        return "string_array"
    raise TypeError(f"no ROS parameter type for {tp}")


def schema(cls: type) -> tuple[ParamSpec, ...]:
    """The :class:`ParamSpec` of every field of a schema dataclass, in field order."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        m = f.metadata
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        rng = m.get("range")
        out.append(ParamSpec(
            name=f.name, type=_type_name(hints[f.name]), default=default,
            description=m.get("description", ""), read_only=m.get("read_only", True),
            range=None if rng is None else (rng[0], rng[1]), choices=m.get("choices", ()),
            required=m.get("required", False), core_field=m.get("core_field", "")))
    return tuple(out)


def _type_ok(spec: ParamSpec, v: Any) -> bool:
    if spec.type == "bool":
        return isinstance(v, bool)
    if spec.type == "integer":
        return isinstance(v, int) and not isinstance(v, bool)
    if spec.type == "double":
        # rclpy refuses an integer for a double parameter: YAML `1` must be written `1.0`.
        return isinstance(v, float)
    if spec.type == "string":
        return isinstance(v, str)
    return isinstance(v, (list, tuple)) and all(isinstance(x, str) for x in v)


def check_value(spec: ParamSpec, v: Any) -> str | None:
    """Why ``v`` is not a valid value of ``spec`` (None if it is)."""
    if not _type_ok(spec, v):
        hint = " (write it with a decimal point)" if spec.type == "double" and isinstance(v, int) \
            else ""
        return f"'{spec.name}' must be {spec.type}, got {type(v).__name__} {v!r}{hint}"
    if spec.range is not None and not spec.range[0] <= v <= spec.range[1]:
        return (f"'{spec.name}' = {v!r} is outside [{spec.range[0]:g}, {spec.range[1]:g}]")
    if spec.choices and v not in spec.choices:
        return f"'{spec.name}' = {v!r} is not one of {', '.join(spec.choices)}"
    return None


def check_values(cls: type, values: dict[str, Any], *, where: str = "") -> list[str]:
    """Problems of a ``{name: value}`` dict against a schema (unknown keys included)."""
    specs = {s.name: s for s in schema(cls)}
    pre = f"{where}: " if where else ""
    errors = []
    for k, v in values.items():
        if k in BUILTIN_PARAMS:
            continue
        if k not in specs:
            errors.append(f"{pre}unknown parameter '{k}' (known: {', '.join(specs)})")
            continue
        err = check_value(specs[k], v)
        if err:
            errors.append(pre + err)
    return errors


def _node_of_key(key: str) -> str | None:
    """``/**/encoder_node``, ``/cav_0/encoder_node``, ``encoder_node`` -> ``encoder_node``;
    ``/**`` (every node) -> ``*``."""
    if key.strip("/") in ("**", "*"):
        return "*"
    return key.rstrip("/").rsplit("/", 1)[-1]


def check_params_file(path: str | Path) -> list[str]:
    """Every problem of a ROS params file against the schemas ([] = fine)."""
    import yaml

    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        return [f"{path}: cannot read: {exc}"]
    if not isinstance(doc, dict):
        return [f"{path}: top level must be a mapping of node names, got {type(doc).__name__}"]
    errors = []
    for key, body in doc.items():
        node = _node_of_key(str(key))
        where = f"{path.name}: {key}"
        if not isinstance(body, dict) or set(body) != {"ros__parameters"}:
            errors.append(f"{where}: must hold exactly one key 'ros__parameters'")
            continue
        values = body["ros__parameters"] or {}
        if node == "*":
            # Parameters for every node: each must be valid for all nodes that know it.
            for k, v in values.items():
                owners = [c for c in SCHEMAS.values() if k in {s.name for s in schema(c)}]
                if k not in BUILTIN_PARAMS and not owners:
                    errors.append(f"{where}: unknown parameter '{k}' (no node declares it)")
                for c in owners:
                    errors += check_values(c, {k: v}, where=where)
            continue
        if node not in SCHEMAS:
            errors.append(f"{where}: unknown node '{node}' (known: {', '.join(SCHEMAS)})")
            continue
        errors += check_values(SCHEMAS[node], _yaml_values(values), where=where)
    return errors


def _yaml_values(values: dict[str, Any]) -> dict[str, Any]:
    # rcl cannot load an empty YAML list, so string arrays are written [""]: "" means empty.
    return {k: ([x for x in v if x] if isinstance(v, list) else v) for k, v in values.items()}


# -- generated files ------------------------------------------------------------------------------
def _default_md(s: ParamSpec) -> str:
    if s.type == "string_array":
        return "`[]`"
    if s.type == "string":
        return f"`{s.default}`" if s.default else '`""`'
    return f"`{str(s.default).lower() if s.type == 'bool' else s.default}`"


def markdown_table(cls: type) -> str:
    """The docs/nodes.md parameter table of one node (generated; do not edit by hand)."""
    rows = ["| parameter | type | default | values | run time | meaning |",
            "|---|---|---|---|---|---|"]
    for s in schema(cls):
        if s.range is not None:
            values = f"{s.range[0]:g} .. {s.range[1]:g}"
        elif s.choices:
            values = " \\| ".join(f"`{c}`" for c in s.choices)
        else:
            values = ""
        meaning = ("**required**; " if s.required else "") + s.description.replace("|", "\\|")
        rows.append(f"| `{s.name}` | {s.type} | {_default_md(s)} | {values} | "
                    f"{'read-only' if s.read_only else 'changeable'} | {meaning} |")
    return "\n".join(rows)


def _yaml_scalar(s: ParamSpec) -> str:
    import json

    if s.type == "string_array":
        return "[" + ", ".join(json.dumps(x) for x in s.default) + "]" if s.default else '[""]'
    if s.type == "bool":
        return "true" if s.default else "false"
    if s.type == "string":
        return json.dumps(s.default) if s.default == "" or ":" in s.default else s.default
    return repr(s.default)


def params_yaml() -> str:
    """config/nodes.yaml (generated from the schema; do not edit by hand)."""
    lines = [
        "# ROS 2 parameters of the v2x_ahd_ros nodes (rclpy --params-file), with their defaults.",
        "# GENERATED from v2x_ahd_ros/runtime/params.py by",
        "#   python -m v2x_ahd_ros.runtime.params --write",
        "# Edit the schema there, not this file; for your own deployment copy it and change",
        "# values (`python -m v2x_ahd_ros.runtime.params --check-file my.yaml` checks a copy).",
        "# Keys are `/**/<node>:` so they also match nodes started in a namespace. Per-agent",
        "# values (agent_id, agent_type, sensor_height, ego_id, agents, checkpoint) are usually",
        "# given on the command line or by v2x-ahd-launch from the bag's agent list.",
    ]
    for node, cls in SCHEMAS.items():
        lines += ["", f"/**/{node}:", "  ros__parameters:"]
        for s in schema(cls):
            note = []
            if s.required:
                note.append("required")
            if s.range is not None:
                note.append(f"{s.range[0]:g}..{s.range[1]:g}")
            if s.choices:
                note.append(" | ".join(s.choices))
            if not s.read_only:
                note.append("changeable at run time")
            text = s.description.replace("`", "") + (f" [{'; '.join(note)}]" if note else "")
            lines += [f"    # {ln}" for ln in _wrap(text, 92)]
            lines.append(f"    {s.name}: {_yaml_scalar(s)}")
    return "\n".join(lines) + "\n"


def _wrap(text: str, width: int) -> list[str]:
    import textwrap

    return textwrap.wrap(text, width) or [""]


_MARK = re.compile(r"(<!-- params:(?P<node>\w+) -->\n)(?P<body>.*?)(\n<!-- /params -->)", re.S)


def render_docs(text: str) -> str:
    """docs/nodes.md with each ``<!-- params:<node> -->`` block replaced by its table."""
    found = set()

    def sub(m: re.Match) -> str:
        node = m.group("node")
        if node not in SCHEMAS:
            raise ValueError(f"docs marker for unknown node '{node}'")
        found.add(node)
        return m.group(1) + markdown_table(SCHEMAS[node]) + m.group(4)

    out = _MARK.sub(sub, text)
    missing = set(SCHEMAS) - found
    if missing:
        raise ValueError("docs/nodes.md lacks the marker(s) "
                         + ", ".join(f"<!-- params:{n} -->" for n in sorted(missing)))
    return out


def generated_files(root: Path = REPO) -> dict[Path, str]:
    """Path -> the content the schema generates for it."""
    docs = root / "docs" / "nodes.md"
    return {root / "config" / "nodes.yaml": params_yaml(),
            docs: render_docs(docs.read_text())}


def write_generated(root: Path = REPO, check: bool = False) -> list[Path]:
    """Write (or with ``check``, only compare) the generated files; returns those that
    differed."""
    stale = []
    for path, text in generated_files(root).items():
        if not path.is_file() or path.read_text() != text:
            stale.append(path)
            if not check:
                path.write_text(text)
    return stale


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m v2x_ahd_ros.runtime.params",
                                description=__doc__.split("\n\n")[0])
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--write", "--write-docs", action="store_true",
                   help="rewrite config/nodes.yaml and docs/nodes.md's tables from the schema")
    g.add_argument("--check", action="store_true",
                   help="exit 1 if config/nodes.yaml or docs/nodes.md differ from the schema")
    g.add_argument("--check-file", type=Path, metavar="YAML",
                   help="check a params file against the schema")
    args = p.parse_args(argv)
    if args.check_file is not None:
        errors = check_params_file(args.check_file)
        for e in errors:
            print(e)
        print(f"{args.check_file}: {'ok' if not errors else f'{len(errors)} problem(s)'}")
        return 1 if errors else 0
    stale = write_generated(check=args.check)
    for path in stale:
        print(f"{'stale' if args.check else 'wrote'}: {path.relative_to(REPO)}")
    if args.check and stale:
        print("run: python -m v2x_ahd_ros.runtime.params --write")
        return 1
    if not stale:
        print("up to date")
    return 0


if __name__ == "__main__":
    sys.exit(main())
