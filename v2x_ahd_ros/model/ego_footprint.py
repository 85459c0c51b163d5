"""The ego's own vehicle: never a detection for that ego (numpy only, no torch).

A vehicle ego's sensor sits on its own car. Other agents see that car, so a cooperative model
may put a box on the ego's origin; such a box is dropped and counted. The footprint is a BEV
rectangle in the ego's (height-normalized) sensor frame:
- live (nodes, ``postprocess``): ``HeadConfig.ego_footprint_lw`` centred at
  ``HeadConfig.ego_footprint_xy`` relative to the sensor, heading +x (the agent list has no size
  field: adding one would change the AgentInfo message hash and the bags already recorded);
- recorded data (training view, evaluator, and the offline detections of every strategy,
  ``strategy.base.recorded_footprints``): the GT box that contains the ego sensor's BEV
  position (``data.view.ego_box_index``), the true size of that ego's car. One configured
  size cannot fit every ego of a recording (the generator's cars run from 3.5 to 5.4 m).

A box is "on the footprint" when the intersection of the two BEV rectangles covers more than
``min_overlap`` of the smaller one: a box on the ego itself covers most of it, a neighbour in
the next lane or parked alongside (gap >= ~0.3 m) does not, even with a slightly wide box.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .iou import box_corners_bev, candidate_pairs, convex_quad_intersection_area

__all__ = ["cover_fraction", "ego_box_index", "footprint_box", "on_footprint",
           "split_on_footprint"]


def footprint_box(head_cfg: Any, recorded: np.ndarray | None = None) -> np.ndarray | None:
    """(1, 7) footprint box of ``HeadConfig`` (z 0, height 1: BEV only), or None when off.
    ``recorded`` (the ego's own box as recorded, offline) replaces the configured size and
    place; the configured footprint still switches the filter on or off."""
    lw = tuple(float(v) for v in head_cfg.ego_footprint_lw)
    if min(lw) <= 0:
        return None
    if recorded is not None and np.asarray(recorded).size:
        return np.asarray(recorded, dtype=np.float64).reshape(-1, 7)[:1]
    x, y = (float(v) for v in head_cfg.ego_footprint_xy)
    return np.array([[x, y, 0.0, lw[0], lw[1], 1.0, 0.0]])


def cover_fraction(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, M) BEV intersection area of a[i] and b[j] over the smaller of the two areas."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 7)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 7)
    out = np.zeros((len(a), len(b)))
    if len(a) == 0 or len(b) == 0:
        return out
    ii, jj = np.nonzero(candidate_pairs(a, b))      # only pairs whose bounds overlap
    if len(ii):
        inter = convex_quad_intersection_area(box_corners_bev(a[ii]), box_corners_bev(b[jj]))
        smaller = np.minimum(a[ii, 3] * a[ii, 4], b[jj, 3] * b[jj, 4])
        out[ii, jj] = inter / np.maximum(smaller, 1e-9)
    return out


def on_footprint(boxes: np.ndarray, footprint: np.ndarray | None,
                 min_overlap: float = 0.2) -> np.ndarray:
    """(N,) bool: boxes covering more than ``min_overlap`` of the footprint (or of themselves).

    ``footprint`` (1, 7) or (7,) in the boxes' frame; None or empty: no box is on it.
    """
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    if footprint is None or np.asarray(footprint).size == 0 or len(b) == 0:
        return np.zeros(len(b), dtype=bool)
    if not 0.0 < min_overlap <= 1.0:
        raise ValueError(f"min_overlap must lie in (0, 1], got {min_overlap}")
    return cover_fraction(b, np.asarray(footprint).reshape(-1, 7)).max(axis=1) > min_overlap


def split_on_footprint(boxes: np.ndarray, footprint: np.ndarray | None,
                       min_overlap: float = 0.2) -> tuple[np.ndarray, int]:
    """(indices of the boxes kept, number dropped for lying on the footprint)."""
    hit = on_footprint(boxes, footprint, min_overlap)
    return np.nonzero(~hit)[0].astype(np.int64), int(hit.sum())


def ego_box_index(boxes: np.ndarray, xy: tuple[float, float] = (0.0, 0.0)) -> int | None:
    """Index of the box (ego frame, (K, 7)) whose BEV footprint contains ``xy`` (the ego sensor,
    i.e. the ego's own vehicle), the one with the nearest centre when several do; None if none.
    """
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    if b.shape[0] == 0:
        return None
    dx, dy = xy[0] - b[:, 0], xy[1] - b[:, 1]
    c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
    u, v = c * dx + s * dy, -s * dx + c * dy               # xy in each box's own frame
    inside = (np.abs(u) <= b[:, 3] / 2) & (np.abs(v) <= b[:, 4] / 2)
    if not inside.any():
        return None
    d = np.where(inside, np.hypot(dx, dy), np.inf)
    return int(np.argmin(d))
