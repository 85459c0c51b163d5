"""Write one scenario as a rosbag2 directory (MCAP storage, zstd-compressed chunks, metadata.yaml).

Uses rosbags' Writer with ``CompressionMode.STORAGE``: MCAP chunks (~1 MiB uncompressed) are zstd
compressed inside the .mcap file, which ``ros2 bag``, rosbags' AnyReader and the ``mcap`` library
all read natively (unlike FILE mode, which compresses the whole file). Messages stream to disk
chunk by chunk; nothing of the bag is kept in memory.

Crash safety: :meth:`ScenarioWriter.flush` closes the pending chunk and pushes it to the OS, so a
process killed later (SIGKILL, power loss with ``fsync=True``) loses at most what came after it;
``v2x-ahd-bag-repair`` (bag/repair.py) rebuilds summary, footer and metadata.yaml of such a file.
``flush_period_s`` makes every write flush once that much time has passed since the last flush
(the recorder also flushes from a timer when nothing arrives).
"""

from __future__ import annotations

import logging
import os
import shutil
import time
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from v2x_ahd_ros.bag.layout import (
    AGENTS_TOPIC,
    AGENTS_TYPE,
    CLOUD_TYPE,
    DETECTIONS_TYPE,
    GT_TOPIC,
    MAP_FRAME,
    POSE_TYPE,
    TF_TOPIC,
    TF_TYPE,
    AgentInfo,
    detections_topic,
    get_typestore,
    ns_to_sec_nanosec,
)
from v2x_ahd_ros.convert.detections import boxes_to_rosbags_msg
from v2x_ahd_ros.convert.pointcloud import CloudClasses, cloud_msg
from v2x_ahd_ros.convert.poses import TfEdge, pose_stamped_rosbags, tf_message_rosbags

__all__ = ["BagWriteError", "ScenarioWriter"]

log = logging.getLogger(__name__)


class BagWriteError(RuntimeError):
    """Writing a bag failed; the message names the bag and the problem."""


class ScenarioWriter:
    """Context manager writing the bag layout of docs/architecture.md.

    >>> with ScenarioWriter(path, agents) as w:
    ...     w.write_agents(stamp_ns)
    ...     w.write_sweep("cav_0", stamp_ns, points, T_map_sensor)
    ...     w.write_ground_truth(stamp_ns, boxes, ids, classes)
    """

    def __init__(self, path: str | Path, agents: Sequence[AgentInfo], typestore: Any = None,
                 *, compress: bool = True, write_tf: bool = True,
                 quantize_m: float | None = None, layout_channels: bool = True,
                 flush_period_s: float | None = None, fsync: bool = False) -> None:
        """``quantize_m``: optional lossy rounding of x, y, z to a power-of-two step <= this
        (e.g. 0.004 -> 2**-8 m, error <= 2 mm): zeroed low mantissa bits make the zstd chunks
        about a third smaller for real LiDAR clouds. None (default) stores points exactly.
        ``layout_channels=False``: no channel is created up front (a recorder's bag holds only
        the topics it wrote). ``flush_period_s``: see the module docstring; ``fsync``: flushes
        also wait for the disk."""
        self.path = Path(path)
        self.quant_step: float | None = None
        if quantize_m is not None:
            if not quantize_m > 0:
                raise ValueError(f"quantize_m must be positive, got {quantize_m}")
            self.quant_step = float(2.0 ** np.floor(np.log2(quantize_m)))
        self.agents = {a.name: a for a in agents}
        if len(self.agents) != len(agents):
            raise ValueError(f"{self.path}: duplicate agent names in {[a.name for a in agents]}")
        self.typestore = typestore if typestore is not None else get_typestore()
        self.compress = compress
        self.write_tf = write_tf
        self.layout_channels = layout_channels
        if flush_period_s is not None and not flush_period_s > 0:
            raise ValueError(f"flush_period_s must be positive, got {flush_period_s}")
        self.flush_period_s = flush_period_s
        self.fsync = fsync
        self.flushes = 0
        self._last_flush = time.monotonic()
        self._writer: Any = None
        self._conns: dict[str, Any] = {}
        self._agents_pending = False
        self.counts: dict[str, int] = {}

    # -- life cycle -------------------------------------------------------------------------
    def open(self) -> ScenarioWriter:
        from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

        if self.path.exists():
            raise BagWriteError(f"{self.path}: already exists (rosbag2 refuses to overwrite)")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        w = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        if self.compress:
            w.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        w.open()
        self._writer = w
        if not self.layout_channels:
            self._last_flush = time.monotonic()
            return self
        try:
            self._conn(AGENTS_TOPIC, AGENTS_TYPE)
            for a in self.agents.values():
                self._conn(a.points_topic, CLOUD_TYPE)
                self._conn(a.pose_topic, POSE_TYPE)
            if self.write_tf:
                self._conn(TF_TOPIC, TF_TYPE)
            self._conn(GT_TOPIC, DETECTIONS_TYPE)
        except BaseException:
            # __exit__ never runs when __enter__ raises: close the file here instead of leaking
            # it, and remove the empty bag this call created so a rerun is not refused.
            self._agents_pending = False
            self._writer = None
            self._conns = {}
            w.close()
            shutil.rmtree(self.path, ignore_errors=True)
            raise
        return self

    def flush(self) -> None:
        """Close the pending MCAP chunk (if it holds anything) and hand the file to the OS.

        Uses rosbags' MCAP storage (``storage.close_chunk`` / ``storage.bio``, rosbags 0.11 as
        pinned); everything written before a flush survives a kill of this process.
        """
        if self._writer is None:
            return
        st = getattr(self._writer, "storage", None)
        if st is None or not hasattr(st, "close_chunk") or not hasattr(st, "bio"):
            raise BagWriteError(f"{self.path}: this rosbags version's storage cannot flush chunks")
        if st.chunk.bio.tell():
            st.close_chunk()
        st.bio.flush()
        if self.fsync:
            os.fsync(st.bio.fileno())
        self.flushes += 1
        self._last_flush = time.monotonic()

    def flush_due(self) -> bool:
        """True when ``flush_period_s`` has passed since the last flush."""
        return (self.flush_period_s is not None
                and time.monotonic() - self._last_flush >= self.flush_period_s)

    def close(self) -> None:
        if self._writer is not None:
            if self._agents_pending:  # never leave a bag without its agent list
                self.write_agents(0)
            self._writer.close()
            self._writer = None

    def __enter__(self) -> ScenarioWriter:
        return self.open()

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # -- helpers ------------------------------------------------------------------------------
    def _conn(self, topic: str, msgtype: str, msgdef: str | None = None,
              rihs01: str | None = None, offered_qos: Sequence[Any] = ()) -> Any:
        c = self._conns.get(topic)
        if c is None:
            if self._writer is None:
                raise BagWriteError(f"{self.path}: writer is not open")
            if msgdef is None and msgtype not in self.typestore.fielddefs:
                raise BagWriteError(f"{self.path}: topic {topic}: message type {msgtype} is not "
                                    "registered in the typestore and no msgdef was given")
            kw: dict[str, Any] = {"typestore": self.typestore}
            if msgdef is not None:
                # rosbags needs some hash; all zeros marks "unknown" for a foreign type.
                kw = {"msgdef": msgdef, "rihs01": rihs01 or "RIHS01_" + "0" * 64}
            c = self._writer.add_connection(topic, msgtype,
                                            offered_qos_profiles=list(offered_qos), **kw)
            self._conns[topic] = c
        elif c.msgtype != msgtype:
            raise BagWriteError(f"{self.path}: topic {topic} has type {c.msgtype}, not {msgtype}")
        return c

    def _require_open(self, topic: str) -> None:
        if self._writer is None:
            raise BagWriteError(f"{self.path}: topic {topic}: writer is not open (use it as a "
                                "context manager or call open())")

    def _put(self, topic: str, msgtype: str, stamp_ns: int, msg: Any) -> None:
        self._require_open(topic)
        if self._agents_pending and topic != AGENTS_TOPIC:
            self.write_agents(stamp_ns)
        data = self.typestore.serialize_cdr(msg, msgtype)
        self._writer.write(self._conn(topic, msgtype), int(stamp_ns), data)
        self.counts[topic] = self.counts.get(topic, 0) + 1
        if self.flush_due():
            self.flush()

    def _header(self, stamp_ns: int, frame_id: str) -> Any:
        t = self.typestore.types
        sec, nsec = ns_to_sec_nanosec(stamp_ns)
        stamp = t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)
        return t["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)

    def _agent(self, agent: str | AgentInfo) -> AgentInfo:
        name = agent.name if isinstance(agent, AgentInfo) else agent
        if name not in self.agents:
            raise BagWriteError(f"{self.path}: unknown agent {name!r} (known: {list(self.agents)})")
        return self.agents[name]

    # -- the layout -----------------------------------------------------------------------------
    def write_agents(self, stamp_ns: int | None = None) -> None:
        """Write the /agents list (call once at the start; may repeat).

        With ``stamp_ns=None`` the list is written just before the next message, with its stamp,
        so the bag's start time is the first sweep's (not 0).
        """
        if stamp_ns is None:
            self._agents_pending = True
            return
        self._agents_pending = False
        t = self.typestore.types
        Info = t["v2x_ahd_msgs/msg/AgentInfo"]
        infos = [Info(name=a.name, agent_type=int(a.agent_type), frame_id=a.frame_id,
                      points_topic=a.points_topic, pose_topic=a.pose_topic,
                      sensor_height=float(a.sensor_height)) for a in self.agents.values()]
        msg = t[AGENTS_TYPE](header=self._header(stamp_ns, MAP_FRAME), agents=infos)
        self._put(AGENTS_TOPIC, AGENTS_TYPE, stamp_ns, msg)

    def write_sweep(self, agent: str | AgentInfo, stamp_ns: int, points: np.ndarray,
                    T_map_sensor: np.ndarray) -> None:
        """One LiDAR sweep: PointCloud2 (sensor frame) + PoseStamped (map) + /tf, same stamp."""
        a = self._agent(agent)
        T = np.asarray(T_map_sensor, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise BagWriteError(f"{self.path}: {a.name} @ {stamp_ns}: T_map_sensor must be a "
                                f"finite 4x4, got shape {T.shape}")
        pts = np.asarray(points)
        if pts.ndim != 2 or pts.shape[1] < 4:
            raise ValueError(f"{self.path}: {a.points_topic} @ {stamp_ns}: points must be (N, 4) "
                             f"x, y, z, intensity, got shape {pts.shape}")
        if self.quant_step is not None:
            points = np.array(points, dtype=np.float32, copy=True)
            points[:, :3] = np.round(points[:, :3] / self.quant_step) * self.quant_step
        cloud = cloud_msg(CloudClasses.from_typestore(self.typestore), points, stamp_ns,
                          a.frame_id)
        self._put(a.points_topic, CLOUD_TYPE, stamp_ns, cloud)
        self._put(a.pose_topic, POSE_TYPE, stamp_ns,
                  pose_stamped_rosbags(self.typestore, T, stamp_ns, MAP_FRAME))
        if self.write_tf:
            self._put(TF_TOPIC, TF_TYPE, stamp_ns, tf_message_rosbags(
                self.typestore, [TfEdge(MAP_FRAME, a.frame_id, stamp_ns, T)]))

    def write_ground_truth(self, stamp_ns: int, boxes: np.ndarray, ids: Sequence[Any],
                           classes: Sequence[str]) -> None:
        """All GT objects of a frame in ``map`` (id = stable object id, score 1)."""
        try:
            msg = boxes_to_rosbags_msg(self.typestore, stamp_ns, MAP_FRAME, boxes,
                                       scores=np.ones(len(ids)), classes=classes, ids=ids)
        except ValueError as e:
            raise ValueError(f"{self.path}: {GT_TOPIC} @ {stamp_ns}: {e}") from e
        self._put(GT_TOPIC, DETECTIONS_TYPE, stamp_ns, msg)

    def write_detections(self, ego: str, stamp_ns: int, boxes: np.ndarray, scores: Any,
                         classes: Sequence[str] | None = None, ids: Sequence[Any] | None = None,
                         frame_id: str | None = None) -> None:
        """Detections of ``ego`` on ``/<ego>/detections`` (ego sensor frame by default)."""
        a = self._agent(ego)
        topic = detections_topic(a.name)
        try:
            msg = boxes_to_rosbags_msg(self.typestore, stamp_ns, frame_id or a.frame_id, boxes,
                                       scores=scores, classes=classes, ids=ids)
        except ValueError as e:
            raise ValueError(f"{self.path}: {topic} @ {stamp_ns}: {e}") from e
        self._put(topic, DETECTIONS_TYPE, stamp_ns, msg)

    def write_raw(self, topic: str, msgtype: str, stamp_ns: int, cdr_bytes: bytes | memoryview,
                  msgdef: str | None = None, rihs01: str | None = None,
                  offered_qos: Sequence[Any] = ()) -> None:
        """Already serialized CDR (e.g. from an rclpy raw subscription) at log time ``stamp_ns``.

        ``offered_qos``: rosbags ``Qos`` profiles of the topic's publishers, stored with the
        channel (metadata.yaml ``offered_qos_profiles``) when this write creates it.
        """
        self._require_open(topic)
        if self._agents_pending and topic != AGENTS_TOPIC:
            self.write_agents(stamp_ns)
        self._writer.write(self._conn(topic, msgtype, msgdef, rihs01, offered_qos),
                           int(stamp_ns), bytes(cdr_bytes))
        self.counts[topic] = self.counts.get(topic, 0) + 1
        if self.flush_due():
            self.flush()
