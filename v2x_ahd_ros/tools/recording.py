"""One recording to look at: the scenario's inputs and the nodes' outputs in one mcap, in bag time.

:func:`write_view_bag` merges, into one rosbag2 directory with a single ``.mcap`` file (opens in
Foxglove with ``config/foxglove_layout.json``, in rviz2 via ``ros2 bag play`` with
``config/v2x_ahd.rviz``, and with every mcap tool):

* from the scenario bag, raw: ``/agents``, ``/tf``, ``/tf_static``, the ground truth, and each
  used agent's clouds and poses, for the played sweeps only;
* ``/ground_truth/markers`` (MarkerArray, frame ``map``, green boxes labelled by class), built
  here from the ground truth, so a viewer without vision_msgs plugins shows it too;
* from the live recording (the demo's recorder), raw: the detections, the fusion node's markers
  and everything else it recorded (latency, diagnostics, ``--record-all`` topics), except the
  topics already taken from the scenario.

Every message's log time is **bag time**, so playback, tf lookups and marker lifetimes agree:
messages with a header stamp (detections, markers) are logged at that stamp; headerless ones
(latency, counters) and wall-clock stamped ones (diagnostics) at their receive time moved onto
bag time through the sweep they followed (``wall_of_stamp``: wall time at which each sweep was
played).
"""

from __future__ import annotations

import bisect
import heapq
import shutil
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from v2x_ahd_ros.convert.stamps import stamp_to_ns

__all__ = ["GT_MARKERS_TOPIC", "ViewBag", "write_view_bag"]

GT_MARKERS_TOPIC = "/ground_truth/markers"
MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"
GT_COLOR = (0.2, 0.9, 0.3, 1.0)


@dataclass
class ViewBag:
    path: Path                                  # the rosbag2 directory
    mcap: Path                                  # its one .mcap file
    counts: Counter = field(default_factory=Counter)          # topic -> messages
    types: dict[str, str] = field(default_factory=dict)       # topic -> message type
    span_ns: tuple[int, int] = (0, 0)                        # first, last log time


@dataclass(order=True)
class _Item:
    t: int
    order: int
    topic: str = field(compare=False)
    msgtype: str = field(compare=False)
    conn: Any = field(compare=False)            # source connection (msgdef), None: generated
    raw: bytes = field(compare=False)


def _stamp_of_header(raw: bytes) -> int:
    from v2x_ahd_ros.tools.play import header_stamp_ns

    return header_stamp_ns(raw)


def _scenario_items(reader: Any, agents: Sequence[str], played: set[int], lo: int, hi: int,
                    gt_topic: str, lifetime_s: float) -> Iterator[_Item]:
    keep = {"/agents", "/tf", "/tf_static", gt_topic}
    keep |= {f"/{a}/lidar/points" for a in agents} | {f"/{a}/pose" for a in agents}
    conns = [c for c in reader.connections if c.topic in keep]
    n = 0
    for conn, t, raw in reader.messages(connections=conns):
        n += 1
        topic = conn.topic
        if topic == "/tf":
            msg = reader.deserialize(raw, conn.msgtype)
            stamps = [stamp_to_ns(tr.header.stamp) for tr in msg.transforms]
            if not stamps or not any(lo <= s <= hi for s in stamps):
                continue
            t = min(stamps)
        elif topic not in ("/agents", "/tf_static"):
            stamp = _stamp_of_header(raw)
            if stamp not in played:
                continue
            t = stamp
        else:
            t = min(t, lo)                      # latched context: from the first frame on
        yield _Item(t, n, topic, conn.msgtype, conn, bytes(raw))
        if topic == gt_topic:
            yield _Item(t, n, GT_MARKERS_TOPIC, MARKER_ARRAY, None,
                        _gt_markers(reader.deserialize(raw, conn.msgtype), t, lifetime_s))


def _gt_markers(msg: Any, stamp_ns: int, lifetime_s: float) -> bytes:
    from geometry_msgs.msg import Point
    from rclpy.serialization import serialize_message
    from visualization_msgs.msg import Marker, MarkerArray

    from v2x_ahd_ros.convert.detections import detections_to_boxes
    from v2x_ahd_ros.runtime.markers import build_marker_array, marker_dicts

    d = detections_to_boxes(msg)
    labels = [str(c) for c in getattr(d, "classes", [])] or None
    if labels is not None and len(labels) != len(d.boxes):
        labels = None
    arr = build_marker_array(
        marker_dicts(d.boxes, np.ones(len(d.boxes)), frame_id=msg.header.frame_id or "map",
                     stamp_ns=stamp_ns, ns="ground_truth", lifetime_s=lifetime_s,
                     color=GT_COLOR, labels=labels),
        MarkerArray, Marker, Point)
    return bytes(serialize_message(arr))


class _WallToBag:
    """Receive wall time -> bag time through the latest sweep played before it."""

    def __init__(self, wall_of_stamp: dict[int, int]) -> None:
        pairs = sorted((w, s) for s, w in wall_of_stamp.items())
        self.walls = [w for w, _ in pairs]
        self.stamps = [s for _, s in pairs]

    def __call__(self, wall_ns: int) -> int | None:
        if not self.walls:
            return None
        i = bisect.bisect_right(self.walls, wall_ns) - 1
        if i < 0:
            return self.stamps[0]
        return self.stamps[i] + (wall_ns - self.walls[i])


def _recorded_items(reader: Any, skip: set[str], to_bag: _WallToBag,
                    lo: int) -> list[_Item]:
    items = []
    conns = [c for c in reader.connections if c.topic not in skip]
    for n, (conn, t, raw) in enumerate(reader.messages(connections=conns)):
        if conn.msgtype == MARKER_ARRAY:
            msg = reader.deserialize(raw, conn.msgtype)
            if not msg.markers:
                continue
            st = msg.markers[0].header.stamp
            t_bag = stamp_to_ns(st)
        elif conn.msgtype == "vision_msgs/msg/Detection3DArray":
            t_bag = _stamp_of_header(raw)
        else:
            mapped = to_bag(int(t))
            if mapped is None:
                continue
            t_bag = max(mapped, lo)
        items.append(_Item(t_bag, n, conn.topic, conn.msgtype, conn, bytes(raw)))
    items.sort()
    return items


def write_view_bag(out: str | Path, scenario: str | Path, recorded: str | Path | None, *,
                   agents: Sequence[str], stamps: Sequence[int], wall_of_stamp: dict[int, int],
                   marker_lifetime_s: float, gt_topic: str = "/ground_truth/objects"
                   ) -> ViewBag:
    """Write the viewing bag (see the module docstring); ``out`` is replaced if it exists."""
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    if not stamps:
        raise ValueError("no played sweep: nothing to record")
    out = Path(out)
    if out.exists():
        shutil.rmtree(out)
    played = set(int(s) for s in stamps)
    lo, hi = min(played), max(played)
    res = ViewBag(path=out, mcap=out)
    typestore = get_typestore(Stores.ROS2_JAZZY)
    conns: dict[str, Any] = {}
    first = last = None
    with Writer(out, version=9, storage_plugin=StoragePlugin.MCAP) as w, \
            AnyReader([Path(scenario)]) as src:
        scen_topics = {c.topic for c in src.connections} | {GT_MARKERS_TOPIC}
        rec_items: list[_Item] = []
        if recorded is not None and Path(recorded).is_dir():
            with AnyReader([Path(recorded)]) as rec:
                rec_items = _recorded_items(rec, scen_topics, _WallToBag(wall_of_stamp), lo)
        stream = heapq.merge(_scenario_items(src, agents, played, lo, hi, gt_topic,
                                             marker_lifetime_s), rec_items)
        for it in stream:
            c = conns.get(it.topic)
            if c is None:
                if it.conn is not None:
                    c = w.add_connection(it.topic, it.msgtype, msgdef=it.conn.msgdef.data,
                                         rihs01=it.conn.digest)
                else:
                    c = w.add_connection(it.topic, it.msgtype, typestore=typestore)
                conns[it.topic] = c
                res.types[it.topic] = it.msgtype
            w.write(c, it.t, it.raw)
            res.counts[it.topic] += 1
            first = it.t if first is None else min(first, it.t)
            last = it.t if last is None else max(last, it.t)
    mcaps = sorted(out.glob("*.mcap"))
    if len(mcaps) != 1:
        raise RuntimeError(f"{out}: expected one .mcap file, found {[p.name for p in mcaps]}")
    res.mcap = mcaps[0]
    res.span_ns = (int(first or 0), int(last or 0))
    return res
