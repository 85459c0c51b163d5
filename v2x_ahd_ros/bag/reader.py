"""Streaming reader of scenario bags (rosbag2 directory with MCAP storage, or one .mcap file).

Records are read sequentially with the ``mcap`` library's StreamReader, one chunk at a time, and
decoded with the project's rosbags typestore (types missing from it are registered from the
schemas stored in the bag). Messages are grouped into :class:`SceneFrame` by their header stamp,
with a small re-ordering window, so memory stays bounded by a few frames whatever the bag length.

Bad input never stops the iteration: corrupt chunks, undecodable messages, malformed clouds,
sweeps without a pose, unknown topics are skipped and counted in :attr:`BagReader.stats`, with a
warning naming the file, topic, stamp and problem. A truncated file yields everything before the
cut, then reports the corruption. ``strict=True`` raises :class:`BagError` instead.
"""

from __future__ import annotations

import logging
import struct
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from v2x_ahd_ros.bag.detections import detections_to_boxes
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
    get_typestore,
)
from v2x_ahd_ros.geometry import pose_to_matrix
from v2x_ahd_ros.pointcloud import PointCloudError, cloud_to_xyzi

__all__ = ["BagError", "BagMessage", "BagReader", "FrameInfo", "ReadStats", "SceneFrame"]

log = logging.getLogger(__name__)

_WARN_PER_KEY = 3          # warnings per (reason, topic) before going quiet (counts continue)
_MAX_RECORD = 1 << 30      # refuse records larger than 1 GiB (a corrupt length field)
# A corrupt chunk header may claim any uncompressed size and the decompressor allocates it
# up front: refuse claims beyond this ratio to the compressed bytes (zstd/lz4 on sensor data
# stay far below it).
_MAX_CHUNK_RATIO = 1024


class BagError(RuntimeError):
    """A bag cannot be read (or, with strict=True, has bad content); names file and problem."""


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


@dataclass
class BagMessage:
    """One raw message: serialized CDR plus where it came from."""

    topic: str
    msgtype: str
    log_time_ns: int
    data: bytes
    file: str


@dataclass
class ReadStats:
    """Counters of what was read, skipped or repaired, with the warnings that were emitted."""

    counts: Counter[str] = field(default_factory=Counter)
    warnings: list[str] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)   # file-level corruption reports
    _warned: Counter[tuple[str, str]] = field(default_factory=Counter, repr=False)

    def count(self, reason: str, n: int = 1) -> None:
        self.counts[reason] += n

    def problem(self, reason: str, text: str, key: str = "", n: int = 1) -> None:
        """Count ``reason`` and warn (rate-limited per reason and ``key``)."""
        self.counts[reason] += n
        if len(self.warnings) < 1000:
            self.warnings.append(text)
        self._warned[(reason, key)] += 1
        if self._warned[(reason, key)] <= _WARN_PER_KEY:
            log.warning("%s", text)
        elif self._warned[(reason, key)] == _WARN_PER_KEY + 1:
            log.warning("%s (further '%s' warnings for %s are counted silently)", text, reason,
                        key or "this bag")

    @property
    def corrupt(self) -> bool:
        return bool(self.errors)

    def skipped(self) -> dict[str, int]:
        keep = {"messages", "frames", "clouds", "tf", "agents_msgs", "detections", "gt"}
        return {k: v for k, v in self.counts.items() if k not in keep and v}


def _header_stamp(data: bytes | memoryview) -> int:
    """Stamp of the std_msgs/Header that starts the message, read from the CDR bytes directly."""
    if len(data) < 12:
        raise ValueError(f"{len(data)} bytes is too short for a header")
    # Encapsulation id: 0x0000 = CDR BE, 0x0001 = CDR LE (what rosbags decodes). Anything else
    # (XCDR2, parameter lists, garbage) would give a bogus stamp and a frame of its own.
    if data[0] != 0 or data[1] not in (0, 1):
        raise ValueError(f"unsupported CDR encapsulation 0x{data[0]:02x}{data[1]:02x}")
    sec, nsec = struct.unpack_from("<iI" if data[1] == 1 else ">iI", data, 4)
    return sec * 1_000_000_000 + nsec


def _object_id(text: str) -> int:
    """Integer object id of a detection, -1 when it is not one (e.g. '--5', '1.5', '')."""
    try:
        return int(text)
    except ValueError:
        return -1


def _resolve_files(path: Path, stats: ReadStats) -> list[Path]:
    if path.is_file():
        if path.suffix != ".mcap":
            raise BagError(f"{path}: not an .mcap file or rosbag2 directory")
        return [path]
    if not path.is_dir():
        raise BagError(f"{path}: no such bag (file or directory)")
    meta = path / "metadata.yaml"
    if meta.exists():
        try:
            info = yaml.safe_load(meta.read_text())["rosbag2_bagfile_information"]
        except Exception as e:  # noqa: BLE001 - any parse error is reported the same way
            stats.problem("bad_metadata", f"{meta}: unreadable metadata.yaml ({e}); "
                          "reading the .mcap files of the directory")
        else:
            if info.get("storage_identifier", "mcap") != "mcap":
                raise BagError(f"{path}: storage {info.get('storage_identifier')!r} is not mcap")
            if info.get("compression_mode") == "file":
                raise BagError(f"{path}: file-compressed bags (compression_mode: file) are not "
                               "supported; decompress it or write with chunk compression")
            files = [path / p for p in info.get("relative_file_paths", [])]
            missing = [str(f) for f in files if not f.exists()]
            if missing:
                stats.problem("missing_file", f"{path}: files listed in metadata.yaml are missing: "
                              f"{missing}")
            files = [f for f in files if f.exists()]
            if files:
                return files
    else:
        stats.problem("missing_metadata", f"{path}: no metadata.yaml; reading its .mcap files")
    files = sorted(path.glob("*.mcap"))
    if not files:
        raise BagError(f"{path}: no .mcap files in the bag directory")
    return files


class _Pending:
    """Raw messages of one stamp, waiting for the re-ordering window to pass."""

    __slots__ = ("stamp", "clouds", "poses", "gt", "log_lo", "log_hi")

    def __init__(self, stamp: int) -> None:
        self.stamp = stamp
        self.clouds: dict[str, BagMessage] = {}
        self.poses: dict[str, BagMessage] = {}
        self.gt: BagMessage | None = None
        self.log_lo, self.log_hi = 2**63 - 1, -1


class BagReader:
    """Streaming reader of one scenario bag. See the module docstring."""

    def __init__(self, path: str | Path, *, strict: bool = False, typestore: Any = None,
                 reorder_window_ns: int = 300_000_000,
                 intensity_scale: float | str = "auto") -> None:
        self.path = Path(path)
        self.name = self.path.stem if self.path.is_file() else self.path.name
        self.strict = strict
        self.typestore = typestore if typestore is not None else get_typestore()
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
        self.stats = ReadStats()
        self.files = _resolve_files(self.path, self.stats)
        self._agents: list[AgentInfo] | None = None
        self._by_topic: dict[str, tuple[str, str]] = {}   # topic -> (agent, "points"|"pose")
        self._checked_types: set[str] = set()
        self._own_typestore = False

    # -- problems -------------------------------------------------------------------------------
    def _problem(self, reason: str, text: str, key: str = "", n: int = 1) -> None:
        if self.strict:
            raise BagError(text)
        self.stats.problem(reason, text, key, n)

    # -- raw messages ----------------------------------------------------------------------------
    def _ensure_type(self, msgtype: str, schema: Any, topic: str) -> bool:
        """Make sure the typestore can decode ``msgtype`` (registering the bag's schema)."""
        if msgtype in self._checked_types:
            return True
        if msgtype not in self.typestore.fielddefs:
            if schema is None or not schema.data:
                return False
            from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg
            from rosbags.typesys import get_typestore as _new_store

            text = bytes(schema.data).decode()
            try:
                types = (get_types_from_idl(text) if schema.encoding == "ros2idl"
                         else get_types_from_msg(text, msgtype))
                if not self._own_typestore:
                    # Never register a bag's own types into the shared store: use a private one.
                    from v2x_ahd_ros import msgs

                    store = _new_store(Stores.ROS2_JAZZY)
                    msgs.register_types(store)
                    self.typestore, self._own_typestore = store, True
                self.typestore.register(
                    {k: v for k, v in types.items() if k not in self.typestore.fielddefs})
            except Exception as e:  # noqa: BLE001
                log.debug("cannot register %s from %s: %s", msgtype, topic, e)
                return False
        self._checked_types.add(msgtype)
        return True

    def _iter_file(self, f: Path, topics: set[str] | None,
                   log_range: tuple[int, int] | None = None) -> Iterator[BagMessage]:
        from mcap.records import Channel, Chunk, Footer, Message, Schema
        from mcap.stream_reader import StreamReader, breakup_chunk

        schemas: dict[int, Any] = {}
        channels: dict[int, Any] = {}
        n = 0
        try:
            fh = f.open("rb")
        except OSError as e:
            self._file_error(f, f"cannot open: {e}", 0)
            return
        with fh:
            # No record can be longer than the file: a corrupt length field must not make the
            # stream reader allocate up to _MAX_RECORD bytes (found by test_fuzz_decoders).
            limit = min(_MAX_RECORD, max(f.stat().st_size, 1))
            reader = StreamReader(fh, emit_chunks=True, record_size_limit=limit)
            records = reader.records
            saw_footer = False
            while True:
                try:
                    rec = next(records)
                except StopIteration:
                    break
                except Exception as e:  # noqa: BLE001 - truncated/corrupt: report, keep the rest
                    self._file_error(f, f"{type(e).__name__}: {e}" if str(e) else type(e).__name__,
                                     n)
                    break
                inner: Iterable[Any]
                if isinstance(rec, Chunk):
                    if log_range is not None and (rec.message_end_time < log_range[0]
                                                  or rec.message_start_time > log_range[1]):
                        continue  # cheap skip: the chunk header carries its time range
                    try:
                        claim = int(rec.uncompressed_size)
                        if claim > min(_MAX_RECORD, _MAX_CHUNK_RATIO * len(rec.data) + (1 << 20)):
                            raise ValueError(f"claims {claim} uncompressed bytes for "
                                             f"{len(rec.data)} compressed")
                        inner = breakup_chunk(rec, validate_crc=True)
                    except Exception as e:  # noqa: BLE001 - one bad chunk; later chunks may be fine
                        text = (f"{f}: corrupt chunk (log time {rec.message_start_time}-"
                                f"{rec.message_end_time}) skipped: {type(e).__name__}: {e}")
                        self.stats.errors.append(text)
                        self._problem("corrupt_chunk", text, key=str(f))
                        continue
                else:
                    inner = (rec,)
                for r in inner:
                    if isinstance(r, Schema):
                        schemas[r.id] = r
                    elif isinstance(r, Channel):
                        channels[r.id] = r
                    elif isinstance(r, Message):
                        ch = channels.get(r.channel_id)
                        if ch is None:
                            self._problem("orphan_message", f"{f}: message on unknown channel "
                                          f"{r.channel_id} at {r.log_time} skipped", key=str(f))
                            continue
                        if topics is not None and ch.topic not in topics:
                            continue
                        if log_range is not None and not (log_range[0] <= r.log_time
                                                          <= log_range[1]):
                            continue
                        schema = schemas.get(ch.schema_id)
                        msgtype = schema.name if schema is not None else ""
                        if not self._ensure_type(msgtype, schema, ch.topic):
                            self._problem("unknown_type", f"{f}: topic {ch.topic}: message type "
                                          f"{msgtype or '(no schema)'} cannot be decoded; ignored",
                                          key=ch.topic)
                            continue
                        n += 1
                        yield BagMessage(ch.topic, msgtype, r.log_time, r.data, str(f))
                    elif isinstance(r, Footer):
                        saw_footer = True
            if not saw_footer and not any(e.startswith(f"{f}:") for e in self.stats.errors):
                self._file_error(f, "file ends without a footer (truncated)", n)

    def _seek_file(self, f: Path, topics: set[str], log_range: tuple[int, int]
                   ) -> Iterator[BagMessage]:
        """Messages of ``log_range`` through the chunk index (seeks; reads only those chunks).
        Falls back to a sequential scan when the file has no usable summary (truncated)."""
        from mcap.reader import SeekingReader

        try:
            with f.open("rb") as fh:
                reader = SeekingReader(fh, record_size_limit=_MAX_RECORD)
                summary = reader.get_summary()
                if summary is None or not summary.chunk_indexes:
                    raise ValueError("no summary")
                out = []
                for schema, ch, r in reader.iter_messages(
                        topics=list(topics), starting_at=log_range[0], ending_at=log_range[1],
                        log_time_order=False):
                    msgtype = schema.name if schema is not None else ""
                    if self._ensure_type(msgtype, schema, ch.topic):
                        out.append(BagMessage(ch.topic, msgtype, r.log_time, r.data, str(f)))
        except Exception as e:  # noqa: BLE001 - damaged index: the sequential path reports it
            log.debug("%s: indexed read failed (%s); scanning sequentially", f, e)
            yield from self._iter_file(f, topics, log_range)
            return
        yield from out

    def _file_error(self, f: Path, what: str, n_ok: int) -> None:
        text = (f"{f}: corrupt or truncated bag file after {n_ok} readable messages: {what}; "
                "frames before this point were kept")
        if text not in self.stats.errors:
            self.stats.errors.append(text)
        self._problem("corrupt_file", text, key=str(f))

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[BagMessage]:
        """All raw messages (optionally only ``topics``) in file order, streaming."""
        tset = set(topics) if topics is not None else None
        for f in self.files:
            yield from self._iter_file(f, tset)

    def decode(self, m: BagMessage) -> Any:
        """Deserialize a raw message with the reader's typestore (raises on bad bytes)."""
        return self.typestore.deserialize_cdr(m.data, m.msgtype)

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
                stamp = _header_stamp(m.data)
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
        msgs = (m for f in self.files for m in self._seek_file(f, topics, lr))
        for p in self._collect(msgs, stamp_filter=stamp_ns):
            return self._decode_frame(p)
        return None
