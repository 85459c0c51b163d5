"""``v2x-ahd-import-bag``: a user's rosbag2 (mcap or sqlite3) -> one bag in this project's layout.

A YAML mapping (``config/import_bag_example.yaml``, docs/running.md) names, per agent, the points
topic, the sensor frame, the world frame, the agent type and the sensor height; the labels come
from KITTI label files, SUSTechPOINTS JSON files, or a ``vision_msgs/Detection3DArray`` topic.

How it works (two passes over the input, memory bounded by a few sweeps):

1. ``/tf`` and ``/tf_static`` (names configurable) fill a :class:`~v2x_ahd_ros.tf.TfBuffer`
   holding the whole bag; the header stamps of every sweep are indexed from the raw CDR, and a
   labels topic is decoded (it is small).
2. Frames: every sweep of the *reference agent* (the first agent, or ``reference_agent``) opens a
   frame at its stamp; each other agent contributes its sweep nearest to that stamp within
   ``sync_tolerance_ms`` (each sweep to one frame at most). All sweeps of a frame are written
   with the frame's stamp, since this layout groups a frame by one header stamp; the pose of a
   sweep is looked up at the sweep's *own* stamp (``world_frame <- sensor_frame`` through the tf
   chain, interpolated), so the geometry is exact and only the time label moves (by at most the
   tolerance). An agent whose ``world_frame`` differs from the mapping's is placed in the
   mapping's ``world_frame`` through tf (that edge must be in the bag, e.g. on ``/tf_static``).
   Clouds published in another frame than ``sensor_frame`` are moved into it.
3. Labels: file labels (KITTI, SUSTech) are in the LiDAR frame of ``labels.agent`` (default: the
   reference agent), one file per sweep: the i-th file (sorted by name) belongs to the i-th sweep
   (``match: index``, ``first_sweep`` skips sweeps), or to the sweep nearest to the i-th line of a
   stamps file (``match: stamps``; seconds or integer nanoseconds per line). A labels topic is
   in its header frame at its stamp and goes to the nearest frame within the tolerance. Boxes
   are moved to the world frame; classes are mapped (``labels.classes``, default: the vehicle
   classes; others are dropped and counted). Frames without a label file get no ground truth.

Nothing is silently lost: unmatched sweeps, failed tf lookups, malformed clouds and labels are
skipped, counted by reason and warned about naming topic, stamp and problem.
"""

from __future__ import annotations

import argparse
import logging
import shutil
import sys
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from v2x_ahd_ros.bag.layout import AGENT_INFRASTRUCTURE, AGENT_VEHICLE, AgentInfo
from v2x_ahd_ros.convert.detections import detections_to_boxes
from v2x_ahd_ros.convert.pointcloud import cloud_to_xyzi
from v2x_ahd_ros.convert.stamps import NS_PER_S, cdr_header_stamp, stamp_to_ns
from v2x_ahd_ros.geometry import transform_boxes, transform_points
from v2x_ahd_ros.importer.labels import (
    LabelError,
    LabelSet,
    map_classes,
    read_kitti_calib,
    read_kitti_labels,
    read_sustech_labels,
)
from v2x_ahd_ros.importer.opv2v import ImportStats, sensor_height_from_ground

__all__ = ["AgentMapping", "BagMapping", "LabelMapping", "MappingError", "import_bag",
           "load_mapping", "main"]

log = logging.getLogger("v2x_ahd_ros.importer.user_bag")

_TYPES = {"vehicle": AGENT_VEHICLE, "cav": AGENT_VEHICLE, "0": AGENT_VEHICLE,
          "infrastructure": AGENT_INFRASTRUCTURE, "rsu": AGENT_INFRASTRUCTURE,
          "1": AGENT_INFRASTRUCTURE}


class MappingError(ValueError):
    """The mapping YAML is invalid; the message names the key and what is allowed."""


# -- the mapping -------------------------------------------------------------------------------
@dataclass
class AgentMapping:
    name: str
    points_topic: str
    sensor_frame: str = ""             # default: the clouds' header frame
    world_frame: str = ""              # default: the mapping's world_frame
    agent_type: int = AGENT_VEHICLE    # vehicle | infrastructure
    sensor_height: float | str = "auto"   # metres, "auto" (ground ring) or "tf:<ground frame>"
    intensity_scale: float | str = "auto"


@dataclass
class LabelMapping:
    source: str = "none"               # none | kitti | sustech | topic
    topic: str = ""                    # source: topic (Detection3DArray)
    dir: str = ""                      # source: kitti / sustech (files, sorted by name)
    calib: str = ""                    # kitti, frame camera: one calib file or a folder of them
    kitti_frame: str = "camera"        # camera | lidar
    agent: str = ""                    # whose LiDAR frame file labels are in (default: reference)
    match: str = "index"               # index | stamps
    first_sweep: int = 0               # match: index: label file 0 <-> this sweep
    stamps_file: str = ""              # match: stamps
    classes: dict[str, str] | None = None


@dataclass
class BagMapping:
    agents: list[AgentMapping]
    world_frame: str = "map"
    reference_agent: str = ""
    sync_tolerance_ms: float = 50.0
    tf_topics: list[str] = field(default_factory=lambda: ["/tf"])
    tf_static_topics: list[str] = field(default_factory=lambda: ["/tf_static"])
    max_extrapolation_ms: float = 0.0  # tf lookups this far past the data hold the end value
    labels: LabelMapping = field(default_factory=LabelMapping)

    @property
    def reference(self) -> AgentMapping:
        name = self.reference_agent or self.agents[0].name
        return next(a for a in self.agents if a.name == name)


def _check_keys(d: Any, cls: type, where: str) -> dict[str, Any]:
    if not isinstance(d, dict):
        raise MappingError(f"{where}: expected a mapping, got {type(d).__name__}")
    names = [f.name for f in fields(cls)]
    unknown = sorted(set(d) - set(names))
    if unknown:
        raise MappingError(f"{where}: unknown key(s) {unknown} (valid: {names})")
    return d


def _height(v: Any, where: str) -> float | str:
    if isinstance(v, str) and (v == "auto" or (v.startswith("tf:") and len(v) > 3)):
        return v
    try:
        h = float(v)
    except (TypeError, ValueError):
        raise MappingError(f"{where}: sensor_height must be metres, 'auto' or 'tf:<frame>', got "
                           f"{v!r}") from None
    if not 0.0 < h < 50.0:
        raise MappingError(f"{where}: sensor_height {h} m is not in (0, 50)")
    return h


def parse_mapping(data: Any, base: Path = Path(".")) -> BagMapping:
    """A parsed YAML document -> :class:`BagMapping` (paths relative to ``base``)."""
    d = dict(_check_keys(data, BagMapping, "mapping"))
    if not d.get("agents"):
        raise MappingError("mapping: 'agents' must list at least one agent")
    agents = []
    for i, a in enumerate(d["agents"]):
        where = f"agents[{i}]"
        a = dict(_check_keys(a, AgentMapping, where))
        for k in ("name", "points_topic"):
            if not a.get(k):
                raise MappingError(f"{where}: '{k}' is required")
        t = str(a.get("agent_type", "vehicle")).lower()
        if t not in _TYPES:
            raise MappingError(f"{where}: agent_type {t!r} (valid: vehicle, infrastructure)")
        a["agent_type"] = _TYPES[t]
        a["sensor_height"] = _height(a.get("sensor_height", "auto"), where)
        try:
            AgentInfo(name=str(a["name"]))        # the layout's name rule, checked early
        except ValueError as e:
            raise MappingError(f"{where}: {e}") from None
        agents.append(AgentMapping(**a))
    names = [a.name for a in agents]
    if len(set(names)) != len(names):
        raise MappingError(f"mapping: duplicate agent names {names}")
    d["agents"] = agents
    lab = dict(_check_keys(d.get("labels") or {}, LabelMapping, "labels"))
    src = str(lab.get("source", "none"))
    if src not in ("none", "kitti", "sustech", "topic"):
        raise MappingError(f"labels: source {src!r} (valid: none, kitti, sustech, topic)")
    if src == "topic" and not lab.get("topic"):
        raise MappingError("labels: source 'topic' needs 'topic'")
    if src in ("kitti", "sustech") and not lab.get("dir"):
        raise MappingError(f"labels: source {src!r} needs 'dir'")
    if lab.get("match", "index") not in ("index", "stamps"):
        raise MappingError(f"labels: match {lab.get('match')!r} (valid: index, stamps)")
    if lab.get("match") == "stamps" and not lab.get("stamps_file"):
        raise MappingError("labels: match 'stamps' needs 'stamps_file'")
    for k in ("dir", "calib", "stamps_file"):
        if lab.get(k):
            lab[k] = str((base / str(lab[k])).resolve())
    d["labels"] = LabelMapping(**lab)
    m = BagMapping(**d)
    if m.reference_agent and m.reference_agent not in names:
        raise MappingError(f"mapping: reference_agent {m.reference_agent!r} is not an agent "
                           f"({names})")
    if m.labels.agent and m.labels.agent not in names:
        raise MappingError(f"labels: agent {m.labels.agent!r} is not an agent ({names})")
    if not m.sync_tolerance_ms > 0:
        raise MappingError("mapping: sync_tolerance_ms must be > 0")
    return m


def load_mapping(path: Path) -> BagMapping:
    """Read and validate a mapping YAML; raises :class:`MappingError` naming the file."""
    try:
        data = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError) as e:
        raise MappingError(f"{path}: unreadable mapping: {e}") from e
    try:
        return parse_mapping(data, Path(path).resolve().parent)
    except MappingError as e:
        raise MappingError(f"{path}: {e}") from e


# -- the input bag -----------------------------------------------------------------------------
def _open(path: Path) -> Any:
    from rosbags.highlevel import AnyReader

    from v2x_ahd_ros.bag.layout import get_typestore

    try:
        r = AnyReader([Path(path)], default_typestore=get_typestore())
        r.open()
    except Exception as e:  # noqa: BLE001 - rosbags raises several unrelated types
        raise ValueError(f"{path}: cannot open as a rosbag2 (mcap or sqlite3): {e}") from e
    return r


def _match(ref: np.ndarray, stamps: np.ndarray, tol: int) -> dict[int, int]:
    """stamp -> index of the nearest reference stamp within ``tol``, one stamp per reference."""
    if not len(ref) or not len(stamps):
        return {}
    j = np.clip(np.searchsorted(ref, stamps), 1, len(ref) - 1) if len(ref) > 1 else \
        np.zeros(len(stamps), np.int64)
    if len(ref) > 1:
        left = np.abs(stamps - ref[j - 1]) <= np.abs(stamps - ref[j])
        j = np.where(left, j - 1, j)
    d = np.abs(stamps - ref[j])
    best: dict[int, tuple[int, int]] = {}
    for s, k, dd in zip(stamps.tolist(), j.tolist(), d.tolist(), strict=True):
        if dd <= tol and (k not in best or dd < best[k][1]):
            best[k] = (s, dd)
    return {s: k for k, (s, _) in best.items()}


@dataclass
class _Agent:
    m: AgentMapping
    stamps: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    frame_of: dict[int, int] = field(default_factory=dict)   # sweep stamp -> frame index
    first_raw: Any = None
    height: float = 0.0


def _file_labels(lm: LabelMapping, st: ImportStats) -> list[tuple[Path, LabelSet | None]]:
    """Every label file, sorted by name; None for an unreadable one (keeps the file <-> sweep
    order of the rest)."""
    d = Path(lm.dir)
    ext = ".txt" if lm.source == "kitti" else ".json"
    files = sorted(d.glob(f"*{ext}"))
    if not files:
        raise ValueError(f"labels: no *{ext} files in {d}")
    calib_file = Path(lm.calib) if lm.calib else None
    out = []
    for f in files:
        try:
            if lm.source == "kitti":
                cal = None
                if lm.kitti_frame == "camera":
                    if calib_file is None:
                        raise LabelError(f"{f}: camera-frame KITTI labels need labels.calib")
                    cf = calib_file / f.name if calib_file.is_dir() else calib_file
                    cal = read_kitti_calib(cf)
                ls, dropped = read_kitti_labels(f, cal, frame=lm.kitti_frame,
                                                class_map=lm.classes)
            else:
                ls, dropped = read_sustech_labels(f, class_map=lm.classes)
        except LabelError as e:
            st.warn("bad_label", f"{e}; file skipped")
            out.append((f, None))
            continue
        if dropped:
            st.skipped["label_class_dropped"] += dropped
        out.append((f, ls))
    return out


class _Ids:
    """Stable integer ids for label ids (ints stay; other strings get new numbers)."""

    def __init__(self) -> None:
        self.table: dict[str, int] = {}
        self.next = 1_000_000

    def __call__(self, key: str) -> int:
        try:
            v = int(key)
            if v >= 0:
                return v
        except ValueError:
            pass
        if key in ("", "-1"):
            self.next += 1
            return self.next
        if key not in self.table:
            self.next += 1
            self.table[key] = self.next
        return self.table[key]


def import_bag(src: Path, mapping: BagMapping, out: Path, *, force: bool = False
               ) -> ImportStats:
    """Convert the bag ``src`` into the layout bag ``out`` (see the module docstring)."""
    from v2x_ahd_ros.bag.writer import ScenarioWriter
    from v2x_ahd_ros.tf import TfBuffer, TfError

    src, out = Path(src), Path(out)
    if out.exists():
        if not force:
            raise ValueError(f"{out}: exists (use --force)")
        shutil.rmtree(out)
    st = ImportStats(logger=log)
    tol = int(mapping.sync_tolerance_ms * 1e6)
    agents = {a.name: _Agent(a) for a in mapping.agents}
    by_topic = {a.points_topic: a.name for a in mapping.agents}
    lm = mapping.labels
    reader = _open(src)
    try:
        topics = {c.topic: c.msgtype for c in reader.connections}
        missing = [t for t in by_topic if t not in topics]
        if missing:
            raise ValueError(f"{src}: points topic(s) {missing} not in the bag (topics: "
                             f"{sorted(topics)})")
        if lm.source == "topic" and lm.topic not in topics:
            raise ValueError(f"{src}: labels topic {lm.topic} not in the bag")
        tf_set, static_set = set(mapping.tf_topics), set(mapping.tf_static_topics)
        span_s = max(1.0, reader.duration / NS_PER_S + 10.0)
        tf = TfBuffer(cache_time_s=span_s,
                      max_extrapolation_s=mapping.max_extrapolation_ms / 1000.0)
        # -- pass 1: tf, sweep stamps, labels topic -----------------------------------------
        stamps: dict[str, list[int]] = {n: [] for n in agents}
        det_msgs: list[tuple[int, str, Any]] = []
        conns = [c for c in reader.connections
                 if c.topic in by_topic or c.topic in tf_set | static_set or c.topic == lm.topic]
        for c, _t, raw in reader.messages(connections=conns):
            if c.topic in tf_set or c.topic in static_set:
                try:
                    msg = reader.deserialize(raw, c.msgtype)
                except Exception as e:  # noqa: BLE001
                    st.warn("bad_tf", f"{c.topic}: undecodable tf message ({e}); skipped")
                    continue
                for err in tf.add_tf_message(msg, static=c.topic in static_set):
                    st.warn("bad_tf", f"{c.topic}: transform refused: {err}")
            elif c.topic in by_topic:
                name = by_topic[c.topic]
                if c.msgtype != "sensor_msgs/msg/PointCloud2":
                    raise ValueError(f"{src}: {c.topic} is {c.msgtype}, not PointCloud2")
                try:
                    stamps[name].append(cdr_header_stamp(raw))
                except (ValueError, IndexError) as e:
                    st.warn("bad_cloud", f"{c.topic}: no readable header ({e}); skipped")
                    continue
                if agents[name].first_raw is None:
                    agents[name].first_raw = (c.msgtype, bytes(raw))
            else:
                try:
                    msg = reader.deserialize(raw, c.msgtype)
                    det_msgs.append((stamp_to_ns(msg.header.stamp), str(msg.header.frame_id),
                                     detections_to_boxes(msg)))
                except Exception as e:  # noqa: BLE001
                    st.warn("bad_label", f"{c.topic}: undecodable labels message ({e}); skipped")
        for n, a in agents.items():
            a.stamps = np.unique(np.asarray(stamps[n], dtype=np.int64))
            if len(a.stamps) < len(stamps[n]):
                st.skipped["duplicate_stamp"] += len(stamps[n]) - len(a.stamps)
            if not len(a.stamps):
                raise ValueError(f"{src}: no sweeps on {a.m.points_topic}")
        ref = agents[mapping.reference.name]
        frames = ref.stamps
        for a in agents.values():
            a.frame_of = ({int(s): k for k, s in enumerate(frames)} if a is ref
                          else _match(frames, a.stamps, tol))
            unmatched = len(a.stamps) - len(a.frame_of)
            if unmatched:
                st.warn("unmatched_sweep", f"{a.m.points_topic}: {unmatched} of {len(a.stamps)} "
                        f"sweeps have no {ref.m.name} sweep within {mapping.sync_tolerance_ms} "
                        "ms; skipped")

        def world_of(a: _Agent) -> str:
            return a.m.world_frame or mapping.world_frame

        def sensor_of(a: _Agent, cloud_frame: str) -> str:
            return a.m.sensor_frame or cloud_frame

        # -- sensor heights ---------------------------------------------------------------------
        for n, a in agents.items():
            h = a.m.sensor_height
            msgtype, raw = a.first_raw
            msg = reader.deserialize(raw, msgtype)
            sframe = sensor_of(a, str(msg.header.frame_id))
            if isinstance(h, float):
                a.height = h
            elif h.startswith("tf:"):
                try:
                    T = tf.lookup(h[3:], sframe, int(a.stamps[0]))
                except TfError as e:
                    raise ValueError(f"agent {n}: sensor_height {h}: {e}") from e
                a.height = float(T[2, 3])
            else:
                pts, _ = cloud_to_xyzi(msg, intensity_scale=a.m.intensity_scale)
                cframe = str(msg.header.frame_id)
                if cframe != sframe:
                    pts = transform_points(tf.lookup(sframe, cframe, int(a.stamps[0])), pts)
                fallback = 1.8 if a.m.agent_type == AGENT_VEHICLE else 5.0
                a.height = sensor_height_from_ground(pts, fallback)
            if not 0.0 < a.height < 50.0:
                raise ValueError(f"agent {n}: sensor height {a.height:.2f} m is implausible; set "
                                 "sensor_height in the mapping")

        # -- labels per frame (world frame) -----------------------------------------------------
        ids = _Ids()
        topic_labels: dict[int, tuple[np.ndarray, list[int], list[str]]] = {}
        file_labels: dict[int, LabelSet] = {}
        if lm.source == "topic":
            dstamps = np.array([d[0] for d in det_msgs], dtype=np.int64)
            frame_of = _match(frames, dstamps, tol)
            for s, fid, ds in det_msgs:
                if s not in frame_of:
                    st.warn("unmatched_label", f"{lm.topic} stamp {s}: no frame within "
                            f"{mapping.sync_tolerance_ms} ms; skipped")
                    continue
                keep, cls = map_classes(ds.classes, lm.classes)
                st.skipped["label_class_dropped"] += int((~keep).sum())
                try:
                    T = (np.eye(4) if fid.lstrip("/") == mapping.world_frame
                         else tf.lookup(mapping.world_frame, fid, s))
                except TfError as e:
                    st.warn("label_tf", f"{lm.topic} stamp {s}: {e}; labels skipped")
                    continue
                topic_labels[frame_of[s]] = (transform_boxes(T, ds.boxes[keep]),
                                             [ids(i) for i, k in zip(ds.ids, keep, strict=True)
                                              if k], cls)
        elif lm.source in ("kitti", "sustech"):
            la = agents[lm.agent or ref.m.name]
            files = _file_labels(lm, st)
            if lm.match == "index":
                sweep = [int(s) for s in la.stamps[lm.first_sweep:lm.first_sweep + len(files)]]
            else:
                sweep = _stamps_file_sweeps(Path(lm.stamps_file), la.stamps, len(files), tol, st)
            if len(files) > len(sweep):
                st.warn("label_without_sweep", f"labels: {len(files) - len(sweep)} label files "
                        f"have no sweep of {la.m.name} ({len(la.stamps)} sweeps); skipped")
            for (f, ls), s in zip(files, sweep, strict=False):
                if ls is None:
                    continue
                if s < 0 or s not in la.frame_of:
                    st.warn("label_without_sweep", f"{f}: its sweep is not in any frame; skipped")
                    continue
                file_labels[la.frame_of[s]] = ls
        # -- pass 2: sweeps -> frames -> the layout bag -------------------------------------------
        expected: dict[int, set[str]] = {}
        for n, a in agents.items():
            for k in a.frame_of.values():
                expected.setdefault(k, set()).add(n)
        pending: dict[int, dict[str, Any]] = {}
        infos = [AgentInfo(name=n, agent_type=a.m.agent_type, sensor_height=round(a.height, 3))
                 for n, a in agents.items()]
        next_k = 0
        with ScenarioWriter(out, infos) as w:
            w.write_agents()

            def flush(upto: int | None) -> None:
                nonlocal next_k
                while next_k < len(frames) and (upto is None or next_k <= upto):
                    got = pending.get(next_k, {})
                    if upto is not None and set(got) != expected.get(next_k, set()):
                        return            # still waiting for a sweep of this frame
                    _write_frame(w, next_k, int(frames[next_k]), pending.pop(next_k, {}),
                                 topic_labels, file_labels, lm, ref, ids, st, mapping)
                    next_k += 1

            cloud_conns = [c for c in reader.connections if c.topic in by_topic]
            for c, _t, raw in reader.messages(connections=cloud_conns):
                n = by_topic[c.topic]
                a = agents[n]
                try:
                    s = cdr_header_stamp(raw)
                except (ValueError, IndexError):
                    continue                                   # counted in pass 1
                k = a.frame_of.get(s)
                if k is None or n in pending.get(k, {}):
                    continue
                slot = pending.setdefault(k, {})
                slot[n] = _sweep(reader, c, raw, a, s, tf, world_of(a), mapping.world_frame,
                                 sensor_of, st)
                flush(k)
            flush(None)
    finally:
        reader.close()
    if st.frames == 0:
        raise ValueError(f"{src}: no frame could be written (skipped: {dict(st.skipped)})")
    return st


def _stamps_file_sweeps(path: Path, sweeps: np.ndarray, n: int, tol: int,
                        st: ImportStats) -> list[int]:
    """The sweep stamp nearest to each line of a stamps file (-1 when none within tol)."""
    try:
        vals = [ln.split()[0] for ln in path.read_text().splitlines() if ln.strip()]
        arr = np.array([int(v) if v.isdigit() and len(v) > 12 else round(float(v) * NS_PER_S)
                        for v in vals], dtype=np.int64)
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: unreadable stamps file: {e}") from e
    if len(arr) < n:
        st.warn("label_without_stamp", f"{path}: {len(arr)} stamps for {n} label files")
    got = _match(sweeps, arr[:n], tol)             # label stamp -> sweep index
    return [int(sweeps[got[int(s)]]) if int(s) in got else -1 for s in arr[:n]]


def _sweep(reader: Any, c: Any, raw: Any, a: _Agent, s: int, tf: Any, world: str, out_world: str,
           sensor_of: Any, st: ImportStats) -> tuple[np.ndarray, np.ndarray] | None:
    """Decode one sweep into its sensor frame and look its pose up (None when unusable)."""
    from v2x_ahd_ros.tf import TfError

    where = f"{c.topic} stamp {s}"
    try:
        msg = reader.deserialize(raw, c.msgtype)
        pts, cs = cloud_to_xyzi(msg, intensity_scale=a.m.intensity_scale)
    except Exception as e:  # noqa: BLE001 - PointCloudError or any undecodable CDR
        st.warn("bad_cloud", f"{where}: {e}; skipped")
        return None
    if cs.nonfinite_dropped:
        st.skipped["nonfinite_points"] += cs.nonfinite_dropped
    cframe = str(msg.header.frame_id)
    sframe = sensor_of(a, cframe)
    try:
        T = tf.lookup(world, sframe, s)
        if world.lstrip("/") != out_world.lstrip("/"):
            # The agent's own world frame, placed in the bag's through tf (e.g. a static edge).
            T = tf.lookup(out_world, world, s) @ T
        if cframe.lstrip("/") != sframe.lstrip("/"):
            pts = transform_points(tf.lookup(sframe, cframe, s), pts).astype(np.float32)
    except TfError as e:
        st.warn("no_pose", f"{where}: no pose {world} <- {sframe}: {e}; skipped")
        return None
    return pts, T


def _write_frame(w: Any, k: int, stamp: int, got: dict[str, Any], topic_labels: dict,
                 file_labels: dict, lm: LabelMapping, ref: _Agent, ids: _Ids,
                 st: ImportStats, mapping: BagMapping) -> None:
    ok = {n: v for n, v in got.items() if v is not None}
    if ref.m.name not in ok:
        st.warn("frame_without_reference", f"frame {k} (stamp {stamp}): the reference agent's "
                "sweep is unusable; frame skipped")
        return
    for n in (a.name for a in mapping.agents):       # the mapping's order
        if n in ok:
            w.write_sweep(n, stamp, ok[n][0], ok[n][1])
    boxes = None
    if k in topic_labels:
        boxes, oid, cls = topic_labels[k]
    elif k in file_labels:
        la = lm.agent or ref.m.name
        if la not in ok:
            st.warn("label_without_sweep", f"frame {k}: labels are in {la}'s frame, whose sweep "
                    "is unusable; no ground truth")
        else:
            ls = file_labels[k]
            boxes = transform_boxes(ok[la][1], ls.boxes)
            oid, cls = [ids(i) for i in ls.ids], ls.classes
    if boxes is not None:
        w.write_ground_truth(stamp, boxes, np.asarray(oid, dtype=np.int64), cls)
        st.objects += len(cls)
    elif lm.source != "none":
        st.skipped["frame_without_labels"] += 1
    st.frames += 1
    st.sweeps += len(ok)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="v2x-ahd-import-bag", description=__doc__.split("\n")[0])
    ap.add_argument("bag", type=Path, help="input rosbag2 directory (mcap or sqlite3)")
    ap.add_argument("--mapping", type=Path, required=True, help="mapping YAML (see "
                    "config/import_bag_example.yaml)")
    ap.add_argument("--out", type=Path, required=True, help="output bag directory")
    ap.add_argument("--force", action="store_true", help="overwrite an existing output bag")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s: %(message)s")
    try:
        st = import_bag(a.bag, load_mapping(a.mapping), a.out, force=a.force)
    except (ValueError, OSError) as e:
        print(f"v2x-ahd-import-bag: error: {e}", file=sys.stderr)
        return 2
    skipped = ", ".join(f"{k} {v}" for k, v in sorted(st.skipped.items()) if v) or "none"
    print(f"{a.bag} -> {a.out}: {st.frames} frames, {st.sweeps} sweeps, {st.objects} GT objects; "
          f"skipped: {skipped}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
