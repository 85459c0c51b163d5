"""AP evaluator with the field's protocol (OpenCOOD ``eval_utils``), vectorized.

Protocol, matched decision by decision (see docs in ``ap.py`` for the AP part):
- per frame, predictions are ordered by ``np.argsort(-scores)`` (numpy's default sort on the
  scores as given, exactly the reference call, so ties come out in the same order);
- in that order each prediction takes the unmatched ground truth of highest IoU; ties in IoU go
  to the lowest ground-truth index (``np.argmax`` over the remaining list, which keeps order);
- IoUs are computed on the corners the reference compares: OpenCOOD builds them from float32
  tensors, so by default corners are built in float32 the same way (``corner_precision=
  "float32"``; "float64" = exact corners; they differ only within float32 rounding of a
  threshold, see ``iou.box_geometry``);
- the IoU is rounded to float32 (the reference stores IoUs as float32) and the prediction is a
  TP when ``iou32 >= float32(threshold)`` (the reference tests ``max(ious) < thr`` -> FP, and
  numpy 2 compares a float32 with a Python float in float32); the matched GT is removed;
- a prediction in a frame whose ground truth is used up (or empty) is a FP;
- ground-truth count = all GT boxes of all frames (frames without predictions still count).
IoU is the exact rotated BEV polygon IoU of the footprints (``iou_mode="bev"``, the peers'), or
3D IoU (BEV intersection x z overlap / union volume) with ``iou_mode="3d"``.

The greedy matching runs over prediction ranks (<= predictions per frame), each step vectorized
over all frames of a chunk and all thresholds; IoUs are computed only for pairs whose
axis-aligned bounding boxes overlap (others are exactly 0).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..config import GridSpec
from .ap import SORT_MODES, PRCurve, average_precision, order_for
from .iou import CORNER_PRECISIONS, box_corners_3d, box_geometry, geometry_iou

DEFAULT_THRESHOLDS = (0.3, 0.5, 0.7)
# The peers' GT range [x_min, y_min, z_min, x_max, y_max, z_max] (OpenCOOD GT_RANGE).
PEERS_GT_RANGE = (-140.0, -40.0, -3.0, 140.0, 40.0, 1.0)
_CHUNK_ELEMENTS = 4_000_000     # padded (frames x preds x gts) cells per chunk


@dataclass
class FrameResult:
    """Predictions and ground truth of one frame, all in one frame of reference (ego)."""

    pred_boxes: np.ndarray     # (N, 7) x, y, z, l, w, h, yaw
    pred_scores: np.ndarray    # (N,)
    gt_boxes: np.ndarray       # (K, 7)
    name: str = ""             # for error messages (e.g. "scenario@stamp_ns")


@dataclass
class ThresholdResult:
    threshold: float
    n_tp: int
    n_fp: int
    curves: dict[str, PRCurve]     # "per_frame" and "global_sort"

    @property
    def ap_per_frame(self) -> float:
        return self.curves["per_frame"].ap

    @property
    def ap_global_sort(self) -> float:
        return self.curves["global_sort"].ap


@dataclass
class EvalReport:
    iou_mode: str
    n_frames: int
    n_gt: int
    n_pred: int
    results: dict[float, ThresholdResult] = field(default_factory=dict)
    corner_precision: str = "float32"

    def ap(self, threshold: float, sort: str = "per_frame") -> float:
        if sort not in SORT_MODES:
            raise ValueError(f"unknown AP sort mode {sort!r}; valid: {', '.join(SORT_MODES)}")
        return self.results[threshold].curves[sort].ap

    def to_dict(self, curves: bool = True) -> dict[str, Any]:
        """Plain JSON-able dict; AP keys ``ap_<thr>`` under each sort mode, labelled."""
        out: dict[str, Any] = {
            "protocol": "OpenCOOD eval_utils (greedy per-frame matching, VOC all-point AP)",
            "iou_mode": self.iou_mode,
            "corner_precision": self.corner_precision,
            "counts": {"frames": self.n_frames, "gt": self.n_gt, "predictions": self.n_pred},
            "ap": {
                "per_frame": {f"{t:g}": r.ap_per_frame for t, r in self.results.items()},
                "global_sort": {f"{t:g}": r.ap_global_sort for t, r in self.results.items()},
            },
            "ap_sort_modes": {
                "per_frame": "per-frame lists concatenated without a global sort "
                             "(OpenCOOD default)",
                "global_sort": "all predictions sorted globally by score "
                               "(OpenCOOD --global_sort_detections)",
            },
            "tp_fp": {f"{t:g}": {"tp": r.n_tp, "fp": r.n_fp} for t, r in self.results.items()},
        }
        if curves:
            out["curves"] = {
                mode: {
                    f"{t:g}": {"recall": r.curves[mode].recall.tolist(),
                               "precision": r.curves[mode].precision.tolist()}
                    for t, r in self.results.items()
                }
                for mode in SORT_MODES
            }
        return out

    def format_table(self) -> str:
        thr = list(self.results)
        w = 14
        head = f"{'AP (' + self.iou_mode + ' IoU)':<34}" + "".join(f"{'@' + f'{t:g}':>{w}}"
                                                                   for t in thr)
        lines = [
            f"frames {self.n_frames}  ground truth {self.n_gt}  predictions {self.n_pred}"
            f"  (corners {self.corner_precision})",
            head,
            f"{'per_frame (OpenCOOD default)':<34}"
            + "".join(f"{self.results[t].ap_per_frame:>{w}.4f}" for t in thr),
            f"{'global_sort (sorted by score)':<34}"
            + "".join(f"{self.results[t].ap_global_sort:>{w}.4f}" for t in thr),
            f"{'TP / FP':<34}" + "".join(
                f"{str(self.results[t].n_tp) + '/' + str(self.results[t].n_fp):>{w}}" for t in thr
            ),
        ]
        return "\n".join(lines)


def _box_array(x: np.ndarray) -> np.ndarray:
    arr = np.asarray(x, dtype=np.float64)
    return arr.reshape(0, 7) if arr.size == 0 else arr     # [] and (0,) mean "no boxes"


def _check_frame(i: int, fr: FrameResult) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    where = f"frame {i}" + (f" ({fr.name})" if fr.name else "")
    pb, gb = _box_array(fr.pred_boxes), _box_array(fr.gt_boxes)
    ps = np.asarray(fr.pred_scores).reshape(-1)          # dtype kept: it decides the tie order
    for name, arr in (("pred_boxes", pb), ("gt_boxes", gb)):
        if arr.ndim != 2 or arr.shape[1] != 7:
            raise ValueError(f"{where}: {name} must be (N, 7) x,y,z,l,w,h,yaw, got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{where}: {name} contains NaN or inf")
        if np.any(arr[:, 3:6] <= 0):
            bad = int(np.nonzero(np.any(arr[:, 3:6] <= 0, axis=1))[0][0])
            raise ValueError(f"{where}: {name}[{bad}] has a non-positive size {arr[bad, 3:6]}")
    if ps.shape[0] != pb.shape[0]:
        raise ValueError(f"{where}: {pb.shape[0]} pred_boxes but {ps.shape[0]} pred_scores")
    if not np.all(np.isfinite(ps)):
        raise ValueError(f"{where}: pred_scores contains NaN or inf")
    return pb, ps, gb


def _match_chunk(
    preds: Sequence[np.ndarray], gts: Sequence[np.ndarray], thr32: np.ndarray, mode: str,
    precision: str,
) -> list[np.ndarray]:
    """Greedy matching for frames whose predictions are already in rank order.

    Returns per frame a (T, N_f) bool array of TP flags for each threshold.
    """
    f = len(preds)
    n_max = max((len(p) for p in preds), default=0)
    k_max = max((len(g) for g in gts), default=0)
    n_cnt = np.array([len(p) for p in preds])
    k_cnt = np.array([len(g) for g in gts])
    t = len(thr32)
    if n_max == 0:
        return [np.zeros((t, 0), dtype=bool) for _ in range(f)]
    if k_max == 0:
        return [np.zeros((t, n), dtype=bool) for n in n_cnt]
    pvalid = np.arange(n_max)[None, :] < n_cnt[:, None]
    gvalid = np.arange(k_max)[None, :] < k_cnt[:, None]

    def padded(boxes: Sequence[np.ndarray], valid: np.ndarray, m: int
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        c, a, z = box_geometry(np.concatenate(boxes), precision)
        cc = np.zeros((f, m, 4, 2))
        aa = np.zeros((f, m))
        zz = np.zeros((f, m, 2))
        cc[valid], aa[valid], zz[valid] = c, a, z
        return cc, aa, zz

    pc, pa, pz = padded(preds, pvalid, n_max)
    gc, ga, gz = padded(gts, gvalid, k_max)
    # Candidate pairs: overlapping axis-aligned bounds of the corners (others have IoU 0).
    pmin, pmax = pc.min(axis=2), pc.max(axis=2)                 # (F, N, 2)
    gmin, gmax = gc.min(axis=2), gc.max(axis=2)
    cand = np.all((pmin[:, :, None] < gmax[:, None]) & (gmin[:, None] < pmax[:, :, None]), axis=-1)
    cand &= pvalid[:, :, None] & gvalid[:, None, :]
    fi, ni, ki = np.nonzero(cand)
    iou = np.zeros((f, n_max, k_max), dtype=np.float32)
    if len(fi):
        # The reference keeps IoUs as float32: round here so threshold decisions agree.
        iou[fi, ni, ki] = geometry_iou(pc[fi, ni], pa[fi, ni], pz[fi, ni], gc[fi, ki],
                                       ga[fi, ki], gz[fi, ki], mode).astype(np.float32)
    used = np.broadcast_to(~gvalid, (t, f, k_max)).copy()     # padded GT slots count as used
    tp = np.zeros((t, f, n_max), dtype=bool)
    for r in range(n_max):   # loop over ranks; each step handles all frames and thresholds
        row = np.where(used, np.float32(-1.0), iou[None, :, r, :])         # (T, F, K)
        best = np.argmax(row, axis=-1)                                      # first max
        best_val = np.take_along_axis(row, best[..., None], axis=-1)[..., 0]
        hit = (best_val >= thr32[:, None]) & (~used).any(axis=-1) & pvalid[None, :, r]
        tp[:, :, r] = hit
        tt, ff = np.nonzero(hit)
        used[tt, ff, best[tt, ff]] = True
    return [tp[:, i, : n_cnt[i]] for i in range(f)]


def evaluate(
    frames: Iterable[FrameResult],
    iou_thresholds: Sequence[float] = DEFAULT_THRESHOLDS,
    iou_mode: str = "bev",
    *,
    corner_precision: str = "float32",
) -> EvalReport:
    """AP at each IoU threshold, both sort modes, over all frames (see module docstring).

    ``corner_precision``: "float32" (default) compares the corners the reference computes
    (OpenCOOD builds them from float32 tensors); "float64" uses exact corners. See
    :func:`~v2x_ahd_ros.eval.iou.box_geometry`.
    """
    if iou_mode not in ("bev", "3d"):
        raise ValueError(f"iou_mode must be 'bev' or '3d', got {iou_mode!r}")
    if corner_precision not in CORNER_PRECISIONS:
        raise ValueError(f"corner_precision must be one of {CORNER_PRECISIONS}, "
                         f"got {corner_precision!r}")
    thresholds = tuple(float(x) for x in iou_thresholds)
    if not thresholds:
        raise ValueError("iou_thresholds: need at least one threshold")
    thr32 = np.array(thresholds, dtype=np.float32)

    preds: list[np.ndarray] = []
    scores: list[np.ndarray] = []
    gts: list[np.ndarray] = []
    for i, fr in enumerate(frames):
        pb, ps, gb = _check_frame(i, fr)
        order = np.argsort(-ps)                 # the reference call: same tie order
        preds.append(pb[order])
        scores.append(ps[order].astype(np.float64))
        gts.append(gb)

    tp_frames: list[np.ndarray] = []
    start = 0
    while start < len(preds):
        # Grow the chunk while its padded IoU tensor stays small.
        stop, n_max, k_max = start, 0, 0
        while stop < len(preds):
            n2, k2 = max(n_max, len(preds[stop])), max(k_max, len(gts[stop]))
            if stop > start and (stop - start + 1) * n2 * k2 > _CHUNK_ELEMENTS:
                break
            n_max, k_max, stop = n2, k2, stop + 1
        tp_frames += _match_chunk(preds[start:stop], gts[start:stop], thr32, iou_mode,
                                  corner_precision)
        start = stop

    n_gt = int(sum(len(g) for g in gts))
    n_pred = int(sum(len(p) for p in preds))
    all_scores = np.concatenate(scores) if scores else np.zeros(0)
    all_tp = (np.concatenate(tp_frames, axis=1) if tp_frames
              else np.zeros((len(thresholds), 0), dtype=bool))
    report = EvalReport(iou_mode=iou_mode, n_frames=len(preds), n_gt=n_gt, n_pred=n_pred,
                        corner_precision=corner_precision)
    for ti, thr in enumerate(thresholds):
        flags = all_tp[ti]
        curves = {}
        for mode in SORT_MODES:
            perm = order_for(mode, all_scores)
            curves[mode] = average_precision(flags if perm is None else flags[perm], n_gt)
        n_tp = int(flags.sum())
        report.results[thr] = ThresholdResult(thr, n_tp, int(len(flags) - n_tp), curves)
    return report


def _range_array(eval_range: GridSpec | Sequence[float]) -> np.ndarray:
    if isinstance(eval_range, GridSpec):
        return np.asarray(eval_range.as_array(), dtype=np.float64)
    arr = np.asarray(eval_range, dtype=np.float64).reshape(-1)
    if arr.shape != (6,) or np.any(arr[3:] <= arr[:3]):
        raise ValueError(
            "eval_range must be [x_min, y_min, z_min, x_max, y_max, z_max] with max > min, "
            f"got {arr}"
        )
    return arr


def boxes_in_range_mask(
    boxes: np.ndarray, eval_range: GridSpec | Sequence[float], min_corners: int = 8
) -> np.ndarray:
    """(N,) bool: at least ``min_corners`` of the 8 corners inside the range (bounds inclusive).

    Same test as the peers' ``mask_boxes_outside_range_numpy`` (x, y and z of each corner).
    """
    rng = _range_array(eval_range)
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    if len(b) == 0:
        return np.zeros(0, dtype=bool)
    c = box_corners_3d(b)
    inside = np.all((c >= rng[:3]) & (c <= rng[3:]), axis=-1)
    return inside.sum(axis=1) >= min_corners


def select_gt(
    boxes: np.ndarray,
    eval_range: GridSpec | Sequence[float] = PEERS_GT_RANGE,
    *,
    ids: np.ndarray | None = None,
    min_corners: int = 8,
) -> tuple[np.ndarray, np.ndarray]:
    """The peers' ground-truth selection -> (selected boxes, their indices into ``boxes``).

    ``boxes`` (K, 7) must already be the union of the objects of the agents taking part (those
    within the communication range of the ego), in the evaluation frame (the ego sensor frame;
    the GT of a CoopSample already is, z-shift included). Our bags carry one global object list
    per stamp, so that union is the whole list. Steps:
    1. de-duplicate by ``ids`` when given (first occurrence kept, as the peers' id-keyed dict);
    2. keep boxes of which at least ``min_corners`` (default all 8) corners lie inside
       ``eval_range`` = [x_min, y_min, z_min, x_max, y_max, z_max], bounds inclusive; default the
       peers' [-140, -40, -3, 140, 40, 1]; pass a GridSpec to use the grid's range instead.
    """
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    keep = np.arange(len(b))
    if ids is not None:
        ids_arr = np.asarray(ids).reshape(-1)
        if ids_arr.shape[0] != len(b):
            raise ValueError(f"select_gt: {len(b)} boxes but {ids_arr.shape[0]} ids")
        _, first = np.unique(ids_arr, return_index=True)
        keep = np.sort(first)
    keep = keep[boxes_in_range_mask(b[keep], eval_range, min_corners)]
    return b[keep], keep
