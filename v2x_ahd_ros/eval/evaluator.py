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

Beyond the reference (off unless the frames carry them): ``FrameResult.dontcare_boxes``
(pedestrians, cyclists: this model does not detect them) make a prediction that matched no GT
and covers more than half of such a box neither a TP nor a FP (KITTI's DontCare rule), at each
threshold; ``gt_classes`` give recall per class; ``ego_box`` counts predictions on the ego's own
vehicle. Two GT protocols (``PROTOCOLS``, applied by ``protocol_frame``): ``opencood`` is the
peers' range and filters (compare with published numbers), ``v2`` counts every vehicle up to a
4 m tall truck and makes pedestrians/cyclists don't care.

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
from .iou import CORNER_PRECISIONS, box_corners_3d, box_corners_bev, box_geometry, geometry_iou

DEFAULT_THRESHOLDS = (0.3, 0.5, 0.7)
# The peers' GT range [x_min, y_min, z_min, x_max, y_max, z_max] (OpenCOOD GT_RANGE).
PEERS_GT_RANGE = (-140.0, -40.0, -3.0, 140.0, 40.0, 1.0)
# v2: the same x/y, z up to 3 m above the (height-normalized) sensor = 4.8 m above the ground,
# so that a 4 m tall truck or bus (top at 2.2 m) is kept, with room for slopes.
V2_GT_RANGE = (-140.0, -40.0, -3.0, 140.0, 40.0, 3.0)
# Classes that are never vehicles (data.view.NON_VEHICLE_CLASSES; kept here so that eval
# imports nothing of data/).
NON_VEHICLE_CLASSES = frozenset({"pedestrian", "cyclist"})
DONTCARE_COVER = 0.5        # an unmatched prediction covering > half a don't-care box is ignored


@dataclass(frozen=True)
class EvalProtocol:
    """Which ground truth counts: ``eval_range`` (all 8 corners inside) and classes."""

    name: str
    eval_range: tuple[float, float, float, float, float, float]
    dontcare_non_vehicles: bool   # True: pedestrians/cyclists don't care; False: GT as given
    ego_box_is_gt: bool           # False: a vehicle ego's own car is not in its GT (callers
    #                               drop it: data.view keep_ego_box=False, eval.cli for bags)
    description: str


PROTOCOLS = {
    "opencood": EvalProtocol(
        "opencood", PEERS_GT_RANGE, False, True,
        "the peers' range [-140, -40, -3, 140, 40, 1] and filters (GT as given, every class), "
        "for comparison with published numbers; trucks/buses taller than ~2.8 m drop out"),
    "v2": EvalProtocol(
        "v2", V2_GT_RANGE, True, False,
        "every vehicle class (car, van, truck, bus) in [-140, -40, -3, 140, 40, 3]; "
        "pedestrians and cyclists are don't care; the ego's own car is not GT"),
}
_CHUNK_ELEMENTS = 4_000_000     # padded (frames x preds x gts) cells per chunk


@dataclass
class FrameResult:
    """Predictions and ground truth of one frame, all in one frame of reference (ego)."""

    pred_boxes: np.ndarray     # (N, 7) x, y, z, l, w, h, yaw
    pred_scores: np.ndarray    # (N,)
    gt_boxes: np.ndarray       # (K, 7)
    name: str = ""             # for error messages (e.g. "scenario@stamp_ns")
    gt_classes: Sequence[str] | None = None     # (K,) class per GT box: recall per class
    dontcare_boxes: np.ndarray | None = None    # (D, 7) regions where an unmatched prediction
    #                                             is neither TP nor FP (pedestrians, cyclists)
    ego_box: np.ndarray | None = None           # (1, 7) the ego's own vehicle: counted
    gt_ids: np.ndarray | None = None            # (K,) object ids of gt_boxes, for analyses
    #                                             that follow an object (not used in scoring)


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
    protocol: str = ""                                   # label only (see protocol_frame)
    # class -> {"gt": count, "matched": {threshold: count}}; empty without gt_classes
    per_class: dict[str, dict[str, Any]] = field(default_factory=dict)
    n_dontcare_ignored: dict[float, int] = field(default_factory=dict)   # per threshold
    n_on_ego: int = 0                  # predictions covering the ego's own vehicle (ego_box)

    def class_recall(self, cls: str, threshold: float) -> float:
        c = self.per_class[cls]
        return c["matched"][threshold] / c["gt"] if c["gt"] else 0.0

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
            "eval_protocol": self.protocol,
            "recall_per_class": {
                c: {"gt": v["gt"], **{f"{t:g}": self.class_recall(c, t) for t in self.results}}
                for c, v in self.per_class.items()},
            "dontcare_ignored": {f"{t:g}": n for t, n in self.n_dontcare_ignored.items()},
            "predictions_on_ego": self.n_on_ego,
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
        if self.protocol:
            lines[0] += f"  protocol {self.protocol}"
        for c in sorted(self.per_class):
            label = f"recall {c} ({self.per_class[c]['gt']} GT)"
            lines.append(f"{label:<34}" + "".join(f"{self.class_recall(c, t):>{w}.4f}"
                                                  for t in thr))
        if any(self.n_dontcare_ignored.values()):
            lines.append(f"{'on dont-care (not TP nor FP)':<34}" + "".join(
                f"{self.n_dontcare_ignored.get(t, 0):>{w}}" for t in thr))
        lines.append(f"predictions on the ego's own vehicle: {self.n_on_ego}")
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
    if fr.gt_classes is not None and len(fr.gt_classes) != gb.shape[0]:
        raise ValueError(f"{where}: {gb.shape[0]} gt_boxes but {len(fr.gt_classes)} gt_classes")
    for name in ("dontcare_boxes", "ego_box"):
        extra = getattr(fr, name)
        if extra is not None:
            arr = _box_array(extra)
            if arr.ndim != 2 or arr.shape[1] != 7 or not np.all(np.isfinite(arr)):
                raise ValueError(f"{where}: {name} must be finite (N, 7) boxes, got {arr.shape}")
    return pb, ps, gb


def _match_chunk(
    preds: Sequence[np.ndarray], gts: Sequence[np.ndarray], thr32: np.ndarray, mode: str,
    precision: str,
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Greedy matching for frames whose predictions are already in rank order.

    Returns per frame a (T, N_f) bool array of TP flags for each threshold and a (T, K_f) bool
    array of the GT boxes matched.
    """
    f = len(preds)
    n_max = max((len(p) for p in preds), default=0)
    k_max = max((len(g) for g in gts), default=0)
    n_cnt = np.array([len(p) for p in preds])
    k_cnt = np.array([len(g) for g in gts])
    t = len(thr32)
    no_gt = [np.zeros((t, k), dtype=bool) for k in k_cnt]
    if n_max == 0:
        return [np.zeros((t, 0), dtype=bool) for _ in range(f)], no_gt
    if k_max == 0:
        return [np.zeros((t, n), dtype=bool) for n in n_cnt], no_gt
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
    matched = used & gvalid[None]
    return ([tp[:, i, : n_cnt[i]] for i in range(f)],
            [matched[:, i, : k_cnt[i]] for i in range(f)])


def evaluate(
    frames: Iterable[FrameResult],
    iou_thresholds: Sequence[float] = DEFAULT_THRESHOLDS,
    iou_mode: str = "bev",
    *,
    corner_precision: str = "float32",
    protocol: str = "",
) -> EvalReport:
    """AP at each IoU threshold, both sort modes, over all frames (see module docstring).

    ``protocol`` only labels the report: the GT selection of a protocol is applied when the
    frames are made (``protocol_frame``).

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
    classes: list[np.ndarray] = []
    dontcare: list[np.ndarray] = []       # per frame (N_f,) bool: prediction on a don't-care box
    n_on_ego = 0
    for i, fr in enumerate(frames):
        pb, ps, gb = _check_frame(i, fr)
        order = np.argsort(-ps)                 # the reference call: same tie order
        preds.append(pb[order])
        scores.append(ps[order].astype(np.float64))
        gts.append(gb)
        classes.append(np.asarray(["vehicle"] * len(gb) if fr.gt_classes is None
                                  else [str(c) for c in fr.gt_classes], dtype=object))
        dontcare.append(_covers(pb[order], fr.dontcare_boxes, DONTCARE_COVER, cover_other=True))
        if fr.ego_box is not None:
            n_on_ego += int(_covers(pb, fr.ego_box, 0.2).sum())

    tp_frames: list[np.ndarray] = []
    gt_frames: list[np.ndarray] = []
    start = 0
    while start < len(preds):
        # Grow the chunk while its padded IoU tensor stays small.
        stop, n_max, k_max = start, 0, 0
        while stop < len(preds):
            n2, k2 = max(n_max, len(preds[stop])), max(k_max, len(gts[stop]))
            if stop > start and (stop - start + 1) * n2 * k2 > _CHUNK_ELEMENTS:
                break
            n_max, k_max, stop = n2, k2, stop + 1
        tp_c, gt_c = _match_chunk(preds[start:stop], gts[start:stop], thr32, iou_mode,
                                  corner_precision)
        tp_frames += tp_c
        gt_frames += gt_c
        start = stop

    n_gt = int(sum(len(g) for g in gts))
    n_pred = int(sum(len(p) for p in preds))
    all_scores = np.concatenate(scores) if scores else np.zeros(0)
    all_tp = (np.concatenate(tp_frames, axis=1) if tp_frames
              else np.zeros((len(thresholds), 0), dtype=bool))
    all_dc = np.concatenate(dontcare) if dontcare else np.zeros(0, dtype=bool)
    report = EvalReport(iou_mode=iou_mode, n_frames=len(preds), n_gt=n_gt, n_pred=n_pred,
                        corner_precision=corner_precision, protocol=protocol, n_on_ego=n_on_ego)
    for ti, thr in enumerate(thresholds):
        # Don't care: a prediction that matched nothing and sits on a pedestrian/cyclist leaves
        # the list at this threshold (order of the rest unchanged).
        ignored = all_dc & ~all_tp[ti]
        flags, sc = all_tp[ti][~ignored], all_scores[~ignored]
        report.n_dontcare_ignored[thr] = int(ignored.sum())
        curves = {}
        for mode in SORT_MODES:
            perm = order_for(mode, sc)
            curves[mode] = average_precision(flags if perm is None else flags[perm], n_gt)
        n_tp = int(flags.sum())
        report.results[thr] = ThresholdResult(thr, n_tp, int(len(flags) - n_tp), curves)
    if any(fr_cls.size for fr_cls in classes):
        all_cls = np.concatenate(classes)
        all_matched = np.concatenate(gt_frames, axis=1)            # (T, total GT)
        for c in sorted(set(all_cls.tolist())):
            sel = all_cls == c
            report.per_class[c] = {
                "gt": int(sel.sum()),
                "matched": {thr: int(all_matched[ti, sel].sum())
                            for ti, thr in enumerate(thresholds)}}
    return report


def _covers(pred: np.ndarray, regions: np.ndarray | None, fraction: float,
            cover_other: bool = False) -> np.ndarray:
    """(N,) bool: predictions whose BEV overlap with any region exceeds ``fraction`` of the
    smaller box (``cover_other``: of the region's own area, e.g. a pedestrian covered)."""
    from ..model.ego_footprint import cover_fraction

    if regions is None or np.asarray(regions).size == 0 or len(pred) == 0:
        return np.zeros(len(pred), dtype=bool)
    r = _box_array(regions)
    frac = cover_fraction(pred, r)
    if cover_other:     # intersection / region area, whichever box is smaller
        smaller = np.minimum((pred[:, 3] * pred[:, 4])[:, None], (r[:, 3] * r[:, 4])[None])
        frac = frac * smaller / (r[:, 3] * r[:, 4])[None]
    return frac.max(axis=1) > fraction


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


def _pred_in_range(boxes: np.ndarray, eval_range: Sequence[float]) -> np.ndarray:
    """(N,) bool: all 4 BEV corners inside the x/y part of the range (bounds inclusive)."""
    if len(boxes) == 0:
        return np.zeros(0, dtype=bool)
    c = box_corners_bev(boxes)
    lo = np.array([eval_range[0], eval_range[1]])
    hi = np.array([eval_range[3], eval_range[4]])
    return np.all((c >= lo) & (c <= hi), axis=(1, 2))


def protocol_frame(
    pred_boxes: np.ndarray,
    pred_scores: np.ndarray,
    gt_boxes: np.ndarray,
    *,
    protocol: str = "v2",
    gt_classes: Sequence[str] | None = None,
    gt_ids: np.ndarray | None = None,
    dontcare_boxes: np.ndarray | None = None,
    ego_box: np.ndarray | None = None,
    eval_range: Sequence[float] | None = None,
    name: str = "",
) -> FrameResult:
    """One FrameResult with a protocol's GT selection and the peers' prediction range filter.

    ``opencood``: ``select_gt`` on the peers' range (GT as given, every class; no don't care).
    ``v2``: boxes of ``NON_VEHICLE_CLASSES`` move from the GT to the don't-care boxes, the rest
    (every vehicle class) is selected in ``V2_GT_RANGE``. Both: predictions with a BEV corner
    outside the range's x/y are dropped; ``eval_range`` overrides the protocol's range.
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown evaluation protocol {protocol!r}; valid: "
                         f"{', '.join(PROTOCOLS)}")
    proto = PROTOCOLS[protocol]
    rng = tuple(proto.eval_range if eval_range is None else eval_range)
    pb = np.asarray(pred_boxes, dtype=np.float64).reshape(-1, 7)
    ps = np.asarray(pred_scores).reshape(-1)       # dtype kept: the tie order depends on it
    if ps.shape[0] != pb.shape[0]:
        raise ValueError(f"{name or 'frame'}: {pb.shape[0]} pred_boxes but {ps.shape[0]} scores")
    gb = np.asarray(gt_boxes, dtype=np.float64).reshape(-1, 7)
    cls = (np.full(len(gb), "vehicle", dtype=object) if gt_classes is None
           else np.asarray([str(c) for c in gt_classes], dtype=object))
    if cls.shape[0] != gb.shape[0]:
        raise ValueError(f"{name or 'frame'}: {gb.shape[0]} gt_boxes but {cls.shape[0]} classes")
    ids = None if gt_ids is None else np.asarray(gt_ids).reshape(-1)
    dc = (np.zeros((0, 7)) if dontcare_boxes is None
          else np.asarray(dontcare_boxes, dtype=np.float64).reshape(-1, 7))
    if proto.dontcare_non_vehicles:
        nv = np.isin(cls.astype(str), sorted(NON_VEHICLE_CLASSES))
        dc = np.concatenate([dc, gb[nv]])
        gb, cls = gb[~nv], cls[~nv]
        ids = None if ids is None else ids[~nv]
    else:
        dc = np.zeros((0, 7))
    sel_boxes, idx = select_gt(gb, rng, ids=ids)
    keep = _pred_in_range(pb, rng)
    return FrameResult(pb[keep], ps[keep], sel_boxes, name=name,
                       gt_classes=[str(c) for c in cls[idx]],
                       gt_ids=None if ids is None else ids[idx],
                       dontcare_boxes=dc if len(dc) else None,
                       ego_box=None if ego_box is None or np.asarray(ego_box).size == 0
                       else np.asarray(ego_box, dtype=np.float64).reshape(-1, 7))
