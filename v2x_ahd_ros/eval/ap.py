"""VOC all-point interpolated average precision, as the peers compute it.

Semantics (OpenCOOD ``eval_utils.calculate_ap`` / ``voc_ap``):
- tp/fp flags are accumulated in the given order: ``per_frame`` = frames concatenated, each
  frame's predictions in descending score (no global sort, the OpenCOOD default);
  ``global_sort`` = the same concatenated flags reordered by ``np.argsort(-scores)`` over the
  concatenated per-frame-sorted scores (float64), as its ``global_sort_detections`` option;
- recall = cumTP / n_gt, precision = cumTP / (cumTP + cumFP);
- recall is padded with 0 in front and 1 at the end, precision with 0 at both ends; precision is
  replaced by its running maximum from the right; AP = sum over indices i where the padded recall
  changes of (mrec[i] - mrec[i-1]) * mpre[i].
- n_gt == 0: AP is reported as 0.0 (the reference would divide by zero when any prediction
  exists; returns 0 when there is none).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SORT_MODES = ("per_frame", "global_sort")


@dataclass
class PRCurve:
    """One AP computation: the raw and the interpolated (padded) precision/recall."""

    ap: float
    recall: np.ndarray       # (D,) after each prediction in accumulation order
    precision: np.ndarray    # (D,)
    mrec: np.ndarray         # (D + 2,) padded recall
    mpre: np.ndarray         # (D + 2,) padded, monotone precision envelope


def voc_ap(recall: np.ndarray, precision: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """VOC 2010 all-point AP from raw recall/precision arrays -> (ap, mrec, mpre)."""
    mrec = np.concatenate([[0.0], np.asarray(recall, dtype=np.float64), [1.0]])
    mpre = np.concatenate([[0.0], np.asarray(precision, dtype=np.float64), [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    change = np.nonzero(mrec[1:] != mrec[:-1])[0] + 1
    ap = float(np.sum((mrec[change] - mrec[change - 1]) * mpre[change]))
    return ap, mrec, mpre


def average_precision(tp: np.ndarray, n_gt: int) -> PRCurve:
    """AP of a sequence of TP (True) / FP (False) flags in accumulation order against n_gt."""
    tp = np.asarray(tp, dtype=bool)
    if n_gt == 0:
        empty = np.zeros(0)
        return PRCurve(0.0, empty, empty, np.array([0.0, 1.0]), np.array([0.0, 0.0]))
    ctp = np.cumsum(tp, dtype=np.int64)
    cfp = np.cumsum(~tp, dtype=np.int64)
    recall = ctp / float(n_gt)
    precision = ctp / (ctp + cfp).astype(np.float64)
    ap, mrec, mpre = voc_ap(recall, precision)
    return PRCurve(ap, recall, precision, mrec, mpre)


def order_for(mode: str, scores: np.ndarray) -> np.ndarray | None:
    """Permutation applied to the concatenated flags for a sort mode (None = keep order)."""
    if mode == "per_frame":
        return None
    if mode == "global_sort":
        # Same call as the reference, on the same float64 values -> the same tie order.
        return np.argsort(-np.asarray(scores, dtype=np.float64))
    raise ValueError(f"unknown AP sort mode {mode!r}; valid: {', '.join(SORT_MODES)}")
