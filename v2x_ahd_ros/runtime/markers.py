"""Detections -> rviz markers (plain Python; message classes are handed in by the node).

One ``MarkerArray`` per frame: a DELETEALL first (so a frame with fewer boxes leaves no stale ones
behind), one LINE_LIST with the edges of every box (plus a cross on the front face to show the
heading) and one TEXT_VIEW_FACING score label per box above it. Every marker carries a lifetime so
rviz clears them when the detector stops publishing.

Lifetimes count on the viewer's clock from when a marker arrives (rviz2; Foxglove plays a
recording on its log times). Played from a bag, that clock is bag time, so a lifetime must
cover the gap to the next frame there: :func:`lifetime_for_period` derives it from the sweep
period of the data (a fixed 0.3 s would blink at 2 Hz and pile up at 50 Hz). Lifetime 0 means
"forever" in ROS and is never produced here.
"""

from __future__ import annotations

from typing import Any

import numpy as np

# The dicts -> MarkerArray converter lives in convert/markers.py (re-exported here).
from v2x_ahd_ros.convert.markers import build_marker_array
from v2x_ahd_ros.geometry import boxes_to_corners

__all__ = ["BOX_EDGES", "build_marker_array", "lifetime_for_period", "marker_dicts",
           "sweep_period_s"]

LINE_LIST, TEXT_VIEW_FACING = 5, 9          # visualization_msgs/Marker types
ADD, DELETEALL = 0, 3                       # visualization_msgs/Marker actions

#: Corner index pairs (geometry.BOX_CORNER_ORDER): bottom, top, verticals, front-face cross.
BOX_EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4],
                      [0, 4], [1, 5], [2, 6], [3, 7], [0, 5], [1, 4]], dtype=np.int64)


def sweep_period_s(stamps_ns: Any) -> float:
    """Median gap of sorted unique sweep stamps (s); ValueError with fewer than two stamps."""
    s = np.unique(np.asarray(stamps_ns, dtype=np.int64))
    if s.size < 2:
        raise ValueError(f"need two sweep stamps to know the period, got {s.size}")
    return float(np.median(np.diff(s))) / 1e9


def lifetime_for_period(period_s: float, frames: float = 3.0) -> float:
    """A marker lifetime spanning ``frames`` sweep periods (in the data's time): the next
    frame's DELETEALL replaces the boxes first, a lost frame or two does not blank them, and
    they vanish soon after the detector stops."""
    if not np.isfinite(period_s) or period_s <= 0:
        raise ValueError(f"sweep period must be > 0, got {period_s}")
    return round(float(frames * period_s), 9)      # whole nanoseconds


def marker_dicts(boxes: np.ndarray, scores: np.ndarray, *, frame_id: str, stamp_ns: int,
                 ns: str = "detections", lifetime_s: float = 0.3, line_width: float = 0.1,
                 color: tuple[float, float, float, float] = (1.0, 0.2, 0.2, 1.0),
                 text_height: float = 0.8,
                 labels: list[str] | None = None) -> list[dict[str, Any]]:
    """(K, 7) boxes + (K,) scores -> marker descriptions: DELETEALL, LINE_LIST, K texts
    (the score, or ``labels[k]`` when given)."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    if scores.shape[0] != boxes.shape[0]:
        raise ValueError(f"{boxes.shape[0]} boxes but {scores.shape[0]} scores")
    if labels is not None and len(labels) != boxes.shape[0]:
        raise ValueError(f"{boxes.shape[0]} boxes but {len(labels)} labels")
    if not np.isfinite(lifetime_s) or lifetime_s <= 0:
        # 0 would mean "forever" to rviz: boxes of every frame would pile up.
        raise ValueError(f"marker lifetime must be > 0 s, got {lifetime_s}")
    base = {"frame_id": frame_id, "stamp_ns": int(stamp_ns), "ns": ns,
            "lifetime_s": float(lifetime_s)}
    out: list[dict[str, Any]] = [{**base, "id": 0, "type": LINE_LIST, "action": DELETEALL,
                                  "points": np.zeros((0, 3)), "text": "", "position": (0, 0, 0),
                                  "scale": (0, 0, 0), "color": color}]
    if boxes.shape[0] == 0:
        return out
    corners = boxes_to_corners(boxes)                                 # (K, 8, 3)
    segs = corners[:, BOX_EDGES.reshape(-1)].reshape(-1, 3)          # (K * 28, 3)
    out.append({**base, "id": 0, "type": LINE_LIST, "action": ADD, "points": segs, "text": "",
                "position": (0.0, 0.0, 0.0), "scale": (line_width, 0.0, 0.0), "color": color})
    tops = boxes[:, 2] + boxes[:, 5] / 2 + text_height
    for k in range(boxes.shape[0]):          # one label per box (<= max_detections)
        out.append({**base, "id": k + 1, "type": TEXT_VIEW_FACING, "action": ADD,
                    "points": np.zeros((0, 3)),
                    "text": labels[k] if labels is not None else f"{scores[k]:.2f}",
                    "position": (float(boxes[k, 0]), float(boxes[k, 1]), float(tops[k])),
                    "scale": (0.0, 0.0, text_height), "color": (1.0, 1.0, 1.0, 1.0)})
    return out
