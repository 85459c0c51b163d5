"""Exact rotated BEV non-maximum suppression (polygon IoU), vectorized.

Semantics follow the peers (OpenCOOD ``box_utils.nms_rotated``):
- candidates ordered by ``np.argsort(scores)[::-1]`` (ascending sort reversed, so equal scores
  keep the higher index first) and cut to the top ``top_k``;
- a box is suppressed by a kept, higher-ranked box when their IoU, rounded to float32, is
  strictly greater than ``iou_threshold`` (also taken as float32).

Greedy NMS is the unique solution of ``keep[j] = not any(keep[i] and S[i, j] for i < j)`` with
``S`` the "suppresses" relation on the score-ordered list. Instead of a Python loop over boxes,
it is solved by fixed-point iteration of that equation with one matrix-vector product per step:
after step t every box whose longest suppression chain is shorter than t is final, and a state
that reproduces itself solves the equation, hence equals the greedy result.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .iou import _as_boxes, candidate_pairs, paired_iou


def nms_rotated(
    boxes: np.ndarray, scores: np.ndarray, iou_threshold: float, top_k: int | None = 1000
) -> np.ndarray:
    """Indices (int64, descending score) of the boxes kept by exact rotated BEV NMS."""
    b = _as_boxes(boxes)
    s = np.asarray(scores)
    if s.shape != (len(b),):
        raise ValueError(f"nms_rotated: scores shape {s.shape} does not match {len(b)} boxes")
    if len(b) == 0:
        return np.zeros(0, dtype=np.int64)
    order = np.argsort(s)[::-1]
    if top_k is not None:
        order = order[:top_k]
    ob = b[order]
    n = len(ob)
    ii, jj = np.nonzero(candidate_pairs(ob, ob))
    upper = ii < jj
    ii, jj = ii[upper], jj[upper]
    if len(ii):
        # Edges i -> j (i ranked higher) where i would suppress j; IoU as float32 like the peers.
        hit = paired_iou(ob[ii], ob[jj]).astype(np.float32) > np.float32(iou_threshold)
        ii, jj = ii[hit], jj[hit]
    keep = np.ones(n, dtype=bool)
    for _ in range(n + 1):  # bounded by the longest suppression chain; usually a few steps
        new = np.ones(n, dtype=bool)
        new[jj[keep[ii]]] = False            # suppressed by a box that is currently kept
        if np.array_equal(new, keep):
            break
        keep = new
    return order[keep].astype(np.int64)


def nms_rotated_torch(
    boxes: Any, scores: Any, iou_threshold: float, top_k: int | None = 1000
) -> Any:
    """Torch entry point: same as :func:`nms_rotated`, returns a LongTensor on boxes' device."""
    import torch

    keep = nms_rotated(
        boxes.detach().to("cpu", torch.float64).numpy(),
        scores.detach().to("cpu").numpy(),
        iou_threshold,
        top_k,
    )
    return torch.from_numpy(keep).to(boxes.device)
