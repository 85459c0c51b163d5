"""Scene assembler: raw bag messages -> :class:`SceneFrame` per sweep stamp.

The agent list comes from ``/agents`` (or is inferred from the topic names, with a warning).
Messages are routed by topic to (agent, points | pose) or ground truth, grouped by their header
stamp with a small re-ordering window (memory stays bounded by a few frames whatever the bag
length) and decoded into clouds, poses and GT boxes. Malformed clouds, sweeps without a pose,
unknown topics and late messages are skipped and counted through the record stream's
:meth:`~v2x_ahd_ros.bag.records.McapRecordStream.problem`.
"""

from __future__ import annotations

import logging
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from v2x_ahd_ros.bag.layout import (
    AGENT_INFRASTRUCTURE,
    AGENT_VEHICLE,
    AGENTS_TOPIC,
    CLOUD_TYPE,
    DETECTIONS_TYPE,
    GT_TOPIC,
    POSE_TYPE,
    TF_TOPIC,
    AgentInfo,
    agent_from_topic,
)
from v2x_ahd_ros.bag.records import BagError, BagMessage, McapRecordStream
from v2x_ahd_ros.convert.detections import detections_to_boxes
from v2x_ahd_ros.convert.pointcloud import PointCloudError, cloud_to_xyzi
from v2x_ahd_ros.convert.stamps import cdr_header_stamp
from v2x_ahd_ros.geometry import pose_to_matrix

__all__ = ["FrameInfo", "SceneAssembler", "SceneFrame"]

log = logging.getLogger("v2x_ahd_ros.bag.reader")


@dataclass
class SceneFrame:
    """All messages of one sweep stamp (docs/architecture.md)."""

    stamp_ns: int
    clouds: dict[str, np.ndarray]          # agent -> (N, 4) float32, sensor frame
    poses: dict[str, np.ndarray]           # agent -> T_map_sensor (4, 4) float64
    gt_boxes: np.ndarray                   # (K, 7) in map
    gt_ids: np.ndarray                     # (K,) int64
    gt_classes: list[str]


@dataclass
class FrameInfo:
    """Index entry of one frame, built without decoding clouds (see :meth:`BagReader.scan`)."""

    stamp_ns: int
    log_range: tuple[int, int]             # min/max log time of the frame's messages
    sweeps: frozenset[str]                 # agents with a cloud message at this stamp
    poses: dict[str, np.ndarray]           # agent -> T_map_sensor


def _object_id(text: str) -> int:
    """Integer object id of a detection, -1 when it is not one (e.g. '--5', '1.5', '')."""
    try:
        return int(text)
    except ValueError:
        return -1


class _Pending:
    """Raw messages of one stamp, waiting for the re-ordering window to pass."""

    __slots__ = ("stamp", "clouds", "poses", "gt", "log_lo", "log_hi")

    def __init__(self, stamp: int) -> None:
        self.stamp = stamp
        self.clouds: dict[str, BagMessage] = {}
        self.poses: dict[str, BagMessage] = {}
        self.gt: BagMessage | None = None
        self.log_lo, self.log_hi = 2**63 - 1, -1


class SceneAssembler:
    """Frames of one scenario bag from its :class:`McapRecordStream`."""

    def __init__(self, stream: McapRecordStream, *, reorder_window_ns: int = 300_000_000,
                 intensity_scale: float | str = "auto") -> None:
        self.stream = stream
        self.path = stream.path
        self.stats = stream.stats
        self.reorder_window_ns = int(reorder_window_ns)
        # Checked here: a bad value would otherwise raise on the first cloud, mid-iteration.
        if isinstance(intensity_scale, str):
            if intensity_scale != "auto":
                raise ValueError(f"{self.path}: intensity_scale must be 'auto' or a positive "
                                 f"number, got {intensity_scale!r}")
        elif not float(intensity_scale) > 0:
            raise ValueError(f"{self.path}: intensity_scale must be positive, got "
                             f"{intensity_scale}")
        self.intensity_scale = intensity_scale
        self._agents: list[AgentInfo] | None = None
        self._by_topic: dict[str, tuple[str, str]] = {}   # topic -> (agent, "points"|"pose")

    def _problem(self, reason: str, text: str, key: str = "", n: int = 1) -> None:
        self.stream.problem(reason, text, key, n)

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[BagMessage]:
        return self.stream.messages(topics)

    def decode(self, m: BagMessage) -> Any:
        return self.stream.decode(m)

    # -- agents -------------------------------------------------------------------------------
    @property
    def agents(self) -> list[AgentInfo]:
        """The agent list from /agents, or inferred from the topics (with a warning)."""
        if self._agents is None:
            self._probe_agents()
        assert self._agents is not None
        return self._agents

    def _set_agents(self, agents: list[AgentInfo]) -> None:
        self._agents = agents
        self._by_topic = {}
        for a in agents:
            self._by_topic[a.points_topic] = (a.name, "points")
            self._by_topic[a.pose_topic] = (a.name, "pose")

    def _agents_from_msg(self, m: BagMessage) -> list[AgentInfo] | None:
        try:
            msg = self.decode(m)
            return [AgentInfo.from_msg(a) for a in msg.agents]
        except Exception as e:  # noqa: BLE001
            self._problem("bad_agents", f"{m.file}: {AGENTS_TOPIC} at {m.log_time_ns}: cannot "
                          f"decode the agent list ({e})", key=AGENTS_TOPIC)
            return None

    def _probe_agents(self, horizon_ns: int = 2_000_000_000) -> None:
        """Read the head of the bag until /agents appears or ``horizon_ns`` of log time passed."""
        seen: dict[str, dict[str, Any]] = {}
        t0: int | None = None
        for m in self.messages():
            t0 = m.log_time_ns if t0 is None else t0
            if m.topic == AGENTS_TOPIC:
                agents = self._agents_from_msg(m)
                if agents:
                    self._set_agents(agents)
                    return
            role = agent_from_topic(m.topic)
            if role is not None:
                entry = seen.setdefault(role[0], {})
                if role[1] == "pose" and "z" not in entry and m.msgtype == POSE_TYPE:
                    try:
                        entry["z"] = float(self.decode(m).pose.position.z)
                    except Exception:  # noqa: BLE001 - the frame pass reports bad poses
                        pass
                entry[role[1]] = True
            if m.log_time_ns - t0 > horizon_ns:
                break
        names = sorted(n for n, e in seen.items() if e.get("points"))
        if not names:
            raise BagError(f"{self.path}: no {AGENTS_TOPIC} topic and no /<agent>/lidar/points "
                           "topics to infer the agents from")
        agents = []
        for n in names:
            kind = AGENT_INFRASTRUCTURE if n.startswith("rsu") else AGENT_VEHICLE
            # Without an agent list the sensor height is taken from the pose (ground at z = 0).
            h = seen[n].get("z", 1.8 if kind == AGENT_VEHICLE else 5.0)
            agents.append(AgentInfo(name=n, agent_type=kind, sensor_height=float(h)))
        self._problem("missing_agents", f"{self.path}: no {AGENTS_TOPIC} message; inferred "
                      f"agents {names} from the topics (type from the name, sensor height from "
                      "the pose z)")
        self._set_agents(agents)

    # -- frames -----------------------------------------------------------------------------------
    def _route(self, m: BagMessage) -> tuple[str, str] | None:
        """(agent, role) for a per-agent topic, ('', 'gt') for GT, None for ignored topics."""
        r = self._by_topic.get(m.topic)
        if r is not None:
            want = CLOUD_TYPE if r[1] == "points" else POSE_TYPE
            if m.msgtype != want:
                self._problem("wrong_type", f"{m.file}: topic {m.topic} has type {m.msgtype}, "
                              f"expected {want}; ignored", key=m.topic)
                return None
            return r
        if m.topic == GT_TOPIC:
            if m.msgtype != DETECTIONS_TYPE:
                self._problem("wrong_type", f"{m.file}: topic {m.topic} has type {m.msgtype}, "
                              f"expected {DETECTIONS_TYPE}; ignored", key=m.topic)
                return None
            return ("", "gt")
        if m.topic == AGENTS_TOPIC:
            self.stats.count("agents_msgs")
            return None
        if m.topic == TF_TOPIC:
            self.stats.count("tf")
            return None
        if m.topic.endswith("/detections"):
            self.stats.count("detections")
            return None
        role = agent_from_topic(m.topic)
        if role is not None:
            self._problem("unlisted_agent", f"{m.file}: topic {m.topic} belongs to agent "
                          f"{role[0]!r}, which is not in the agent list; ignored", key=m.topic)
        else:
            self._problem("unknown_topic", f"{m.file}: unknown topic {m.topic} ({m.msgtype}); "
                          "ignored", key=m.topic)
        return None

    def _collect(self, msgs: Iterable[BagMessage], stamp_filter: int | None = None
                 ) -> Iterator[_Pending]:
        """Group routed raw messages by header stamp; yield groups once the window has passed."""
        pending: dict[int, _Pending] = {}
        flushed_upto = -(2**63)
        latest = -(2**63)
        for m in msgs:
            self.stats.count("messages")
            r = self._route(m)
            if r is None:
                continue
            try:
                stamp = cdr_header_stamp(m.data)
            except (ValueError, struct.error, IndexError) as e:
                self._problem("undecodable", f"{m.file}: topic {m.topic} at log time "
                              f"{m.log_time_ns}: no readable header ({e}); skipped", key=m.topic)
                continue
            if stamp_filter is not None and stamp != stamp_filter:
                continue
            if stamp <= flushed_upto:
                self._problem("late_message", f"{m.file}: topic {m.topic} stamp {stamp} arrived "
                              f"after its frame was emitted (> {self.reorder_window_ns} ns late); "
                              "skipped", key=m.topic)
                continue
            p = pending.get(stamp)
            if p is None:
                p = pending[stamp] = _Pending(stamp)
            p.log_lo, p.log_hi = min(p.log_lo, m.log_time_ns), max(p.log_hi, m.log_time_ns)
            agent, role = r
            slot = p.clouds if role == "points" else p.poses if role == "pose" else None
            if slot is None:
                if p.gt is not None:
                    self.stats.count("duplicate_message")
                p.gt = m
            else:
                if agent in slot:
                    self._problem("duplicate_message", f"{m.file}: topic {m.topic} has two "
                                  f"messages with stamp {stamp}; keeping the last", key=m.topic)
                slot[agent] = m
            latest = max(latest, stamp)
            ready = sorted(s for s in pending if s < latest - self.reorder_window_ns)
            for s in ready:
                flushed_upto = max(flushed_upto, s)
                yield pending.pop(s)
        for s in sorted(pending):
            yield pending.pop(s)

    def _poses(self, p: _Pending) -> dict[str, np.ndarray]:
        """Decoded, finite T_map_sensor per agent; bad ones are reported (their sweep is lost)."""
        poses: dict[str, np.ndarray] = {}
        for agent, m in p.poses.items():
            try:
                T = pose_to_matrix(self.decode(m).pose)
                if not np.isfinite(T).all():
                    raise ValueError("non-finite pose")
                poses[agent] = T
            except Exception as e:  # noqa: BLE001
                self._problem("bad_pose", f"{m.file}: topic {m.topic} stamp {p.stamp}: bad pose "
                              f"({e}); the sweep is skipped", key=m.topic)
        return poses

    def _decode_frame(self, p: _Pending) -> SceneFrame | None:
        clouds: dict[str, np.ndarray] = {}
        poses = self._poses(p)
        for agent, m in p.clouds.items():
            if agent not in poses:
                if agent not in p.poses:
                    self._problem("sweep_without_pose", f"{m.file}: topic {m.topic} stamp "
                                  f"{p.stamp}: sweep without a pose on "
                                  f"{self._pose_topic(agent)}; skipped", key=m.topic)
                continue
            try:
                msg = self.decode(m)
            except Exception as e:  # noqa: BLE001
                self._problem("undecodable", f"{m.file}: topic {m.topic} stamp {p.stamp}: cannot "
                              f"deserialize ({type(e).__name__}: {e}); skipped", key=m.topic)
                continue
            try:
                pts, cs = cloud_to_xyzi(msg, intensity_scale=self.intensity_scale)
            except PointCloudError as e:
                self._problem("malformed_cloud", f"{m.file}: topic {m.topic} stamp {p.stamp}: "
                              f"malformed PointCloud2: {e}; skipped", key=m.topic)
                continue
            if cs.nonfinite_dropped:
                self.stats.count("nonfinite_points", cs.nonfinite_dropped)
            if pts.shape[0] == 0:
                why = "all points non-finite" if cs.n_in else "no points"
                self._problem("empty_cloud", f"{m.file}: topic {m.topic} stamp {p.stamp}: empty "
                              f"cloud ({why}); kept as an empty array", key=m.topic)
            self.stats.count("clouds")
            clouds[agent] = pts
        for agent in p.poses:
            if agent not in p.clouds:
                self.stats.count("pose_without_sweep")
        boxes, ids, classes = np.zeros((0, 7)), np.zeros(0, np.int64), []
        if p.gt is not None:
            try:
                ds = detections_to_boxes(self.decode(p.gt))
                boxes, classes = ds.boxes, ds.classes
                ids = np.array([_object_id(i) for i in ds.ids], dtype=np.int64)
                if (ids < 0).any():
                    self._problem("bad_gt_id", f"{p.gt.file}: {GT_TOPIC} stamp {p.stamp}: "
                                  f"{int((ids < 0).sum())} non-integer object ids set to -1",
                                  key=GT_TOPIC)
                self.stats.count("gt")
            except Exception as e:  # noqa: BLE001
                self._problem("bad_gt", f"{p.gt.file}: {GT_TOPIC} stamp {p.stamp}: cannot read "
                              f"ground truth ({e}); frame kept without boxes", key=GT_TOPIC)
        else:
            self.stats.count("frame_without_gt")
        if not clouds:
            self._problem("frame_without_sweeps", f"{self.path}: stamp {p.stamp}: no usable sweep "
                          "in this frame; skipped", key="frames")
            return None
        self.stats.count("frames")
        return SceneFrame(stamp_ns=p.stamp, clouds=clouds, poses=poses, gt_boxes=boxes,
                          gt_ids=ids, gt_classes=classes)

    def _pose_topic(self, agent: str) -> str:
        return next((a.pose_topic for a in self.agents if a.name == agent), f"/{agent}/pose")

    def frames(self) -> Iterator[SceneFrame]:
        """Frames in stamp order (within the re-ordering window), streaming."""
        _ = self.agents  # resolve (or infer) the agent list first
        n = 0
        for p in self._collect(self.messages()):
            fr = self._decode_frame(p)
            if fr is not None:
                n += 1
                yield fr
        if n == 0:
            self._problem("no_frames", f"{self.path}: no usable frame in the bag "
                          f"(problems: {self.stats.skipped()})")
        elif self.stats.skipped():
            log.info("%s: %d frames; skipped/repaired: %s", self.path, n, self.stats.skipped())

    # -- index and random access ---------------------------------------------------------------
    def scan(self) -> list[FrameInfo]:
        """Index the bag: stamps, agents with a sweep and their poses; clouds are not decoded."""
        _ = self.agents
        topics = set(self._by_topic) | {GT_TOPIC}
        out = []
        for p in self._collect(self.messages(topics)):
            # Same pose checks as frames(): an indexed sweep must be readable by frame_at().
            poses = self._poses(p)
            sweeps = frozenset(a for a in p.clouds if a in poses)
            if sweeps:
                out.append(FrameInfo(p.stamp, (p.log_lo, p.log_hi), sweeps, poses))
        return out

    def frame_at(self, stamp_ns: int, log_range: tuple[int, int] | None = None
                 ) -> SceneFrame | None:
        """The frame with header stamp ``stamp_ns``, reading only the chunks of ``log_range``
        (from :meth:`scan`; defaults to the stamp itself, right for bags written by
        ScenarioWriter where log time = stamp)."""
        _ = self.agents
        lr = log_range if log_range is not None else (stamp_ns, stamp_ns)
        topics = set(self._by_topic) | {GT_TOPIC}
        msgs = self.stream.seek(topics, lr)
        for p in self._collect(msgs, stamp_filter=stamp_ns):
            return self._decode_frame(p)
        return None
