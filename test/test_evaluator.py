"""Evaluator against hand-computed cases and a slow loop transcription of the peers' protocol."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from shapely.geometry import Polygon

from v2x_ahd_ros.config import GridSpec
from v2x_ahd_ros.eval import FrameResult, evaluate, select_gt
from v2x_ahd_ros.eval.ap import voc_ap

# ---------------------------------------------------------------------------------------------
# Reference: a straightforward transcription of the protocol's semantics (OpenCOOD eval_utils:
# caluclate_tp_fp, calculate_ap, voc_ap; common_utils.compute_iou), loops and shapely.


def _ref_corners(box, corners):
    """8 corners (bottom face first) of one box: exact float64 ('float64') or as OpenCOOD's
    box_utils.boxes_to_corners_3d computes them on a float32 torch tensor ('torch32')."""
    if corners == "torch32":
        b = torch.tensor(np.asarray(box, dtype=np.float64)[None]).float()
        tmpl = b.new_tensor(([1, -1, -1], [1, 1, -1], [-1, 1, -1], [-1, -1, -1],
                             [1, -1, 1], [1, 1, 1], [-1, 1, 1], [-1, -1, 1])) / 2
        local = b[:, None, 3:6].repeat(1, 8, 1) * tmpl[None]
        ca, sa = torch.cos(b[:, 6]), torch.sin(b[:, 6])
        zero, one = torch.zeros(1), torch.ones(1)
        rot = torch.stack((ca, sa, zero, -sa, ca, zero, zero, zero, one), dim=1).view(-1, 3, 3)
        return (torch.matmul(local, rot) + b[:, None, 0:3])[0].numpy().astype(np.float64)
    x, y, z, length, width, height, yaw = (float(v) for v in box)
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([(x + dx * length * c - dy * width * s, y + dx * length * s + dy * width * c,
                      z + dz * height)
                     for dz in (-0.5, 0.5)
                     for dx, dy in ((0.5, -0.5), (0.5, 0.5), (-0.5, 0.5), (-0.5, -0.5))])


def _ref_iou(det, gt, mode):
    pd = Polygon([(det[i, 0], det[i, 1]) for i in range(4)])
    pg = Polygon([(gt[i, 0], gt[i, 1]) for i in range(4)])
    if mode == "bev":
        return pd.intersection(pg).area / pd.union(pg).area
    lo = max(det[0, 2], gt[0, 2])
    hi = min(det[4, 2], gt[4, 2])
    inter = pd.intersection(pg).area * max(0.0, hi - lo)
    return inter / (pd.area * (det[4, 2] - det[0, 2]) + pg.area * (gt[4, 2] - gt[0, 2]) - inter)


def _ref_tp_fp(det_boxes, det_score, gt_boxes, stat, thr, mode, corners):
    fp, tp = [], []
    order = np.argsort(-det_score)
    det_corners = [_ref_corners(b, corners) for b in det_boxes]
    gt_list = [_ref_corners(b, corners) for b in gt_boxes]
    for i in range(order.shape[0]):
        det = det_corners[order[i]]
        ious = np.array([_ref_iou(det, g, mode) for g in gt_list], dtype=np.float32)
        if len(gt_list) == 0 or np.max(ious) < thr:
            fp.append(1)
            tp.append(0)
            continue
        fp.append(0)
        tp.append(1)
        gt_list.pop(int(np.argmax(ious)))
    stat["score"] += det_score[order].tolist()
    stat["fp"] += fp
    stat["tp"] += tp
    stat["gt"] += gt_boxes.shape[0]


def _ref_voc_ap(rec, prec):
    rec.insert(0, 0.0)
    rec.append(1.0)
    mrec = rec[:]
    prec.insert(0, 0.0)
    prec.append(0.0)
    mpre = prec[:]
    for i in range(len(mpre) - 2, -1, -1):
        mpre[i] = max(mpre[i], mpre[i + 1])
    ap = 0.0
    for i in range(1, len(mrec)):
        if mrec[i] != mrec[i - 1]:
            ap += (mrec[i] - mrec[i - 1]) * mpre[i]
    return ap


def _ref_ap(stat, global_sort):
    if global_sort:
        idx = np.argsort(-np.array(stat["score"]))
        fp = np.array(stat["fp"], dtype=int)[idx].tolist()
        tp = np.array(stat["tp"], dtype=int)[idx].tolist()
    else:
        fp, tp = list(stat["fp"]), list(stat["tp"])
    if stat["gt"] == 0:
        return 0.0
    cum = 0
    for i, v in enumerate(fp):
        fp[i] += cum
        cum += v
    cum = 0
    for i, v in enumerate(tp):
        tp[i] += cum
        cum += v
    rec = [float(t) / stat["gt"] for t in tp]
    prec = [float(t) / (f + t) for t, f in zip(tp, fp, strict=True)]
    return _ref_voc_ap(rec, prec)


def reference_evaluate(frames, thresholds=(0.3, 0.5, 0.7), mode="bev", corners="float64"):
    out = {}
    for thr in thresholds:
        stat = {"tp": [], "fp": [], "gt": 0, "score": []}
        for f in frames:
            _ref_tp_fp(np.asarray(f.pred_boxes), np.asarray(f.pred_scores), np.asarray(f.gt_boxes),
                       stat, thr, mode, corners)
        out[thr] = (_ref_ap(stat, False), _ref_ap(stat, True), sum(stat["tp"]), sum(stat["fp"]))
    return out


# ---------------------------------------------------------------------------------------------


def _car(x, y, yaw=0.0, z=-1.0, length=4.0, width=2.0, height=1.5):
    return [x, y, z, length, width, height, yaw]


def _frame(preds, scores, gts):
    return FrameResult(np.array(preds, dtype=float).reshape(-1, 7),
                       np.array(scores, dtype=float), np.array(gts, dtype=float).reshape(-1, 7))


def test_duplicate_detection_is_one_tp_and_one_fp():
    gt = [_car(0, 0), _car(20, 0)]
    rep = evaluate([_frame([_car(0.1, 0), _car(0, 0.1)], [0.9, 0.8], gt)])
    for thr in (0.3, 0.5, 0.7):
        r = rep.results[thr]
        assert (r.n_tp, r.n_fp) == (1, 1)
        # tp=[1,0], rec=[.5,.5], prec=[1,.5] -> AP = 0.5 * 1
        assert r.ap_per_frame == pytest.approx(0.5, abs=1e-12)
        np.testing.assert_allclose(r.curves["per_frame"].precision, [1.0, 0.5])
    assert (rep.n_frames, rep.n_gt, rep.n_pred) == (1, 2, 2)


def test_45_degree_box_is_tp_at_0_7():
    # Square vs the same square turned 45 deg: IoU = 1/sqrt(2) = 0.7071 (regular octagon).
    sq = _car(5, 5, 0.0, length=2.0, width=2.0)
    det = _car(5, 5, math.pi / 4, length=2.0, width=2.0)
    rep = evaluate([_frame([det], [0.5], [sq])], iou_thresholds=(0.7, 0.71))
    assert rep.results[0.7].n_tp == 1 and rep.ap(0.7) == pytest.approx(1.0)
    assert rep.results[0.71].n_tp == 0 and rep.ap(0.71) == 0.0


def test_iou_exactly_at_threshold_counts_as_tp():
    # 4 x 2 boxes shifted by 1 along x: IoU = 6 / 10 = 0.6 exactly (dyadic corners, so in every
    # precision); the reference's test is 'iou < thr -> FP', so IoU == thr is a TP.
    for precision in ("float32", "float64"):
        rep = evaluate([_frame([_car(1.0, 0)], [0.9], [_car(0, 0)])], iou_thresholds=(0.6, 0.61),
                       corner_precision=precision)
        assert rep.results[0.6].n_tp == 1 and rep.results[0.61].n_tp == 0


# Boxes built to sit exactly on a threshold with non-dyadic coordinates: the verdict depends on
# the float32 rounding of the corners, as in the reference (OpenCOOD builds corners in float32).
BOUNDARY_CASES = [
    (_car(4.0 / 3.0, 0), _car(0, 0), 0.5),                       # IoU 0.5 exactly in reals
    (_car(100 + 4.0 / 3.0, 7), _car(100, 7), 0.5),
    (_car(4 * (1 - 0.6 / 1.3), 0), _car(0, 0), 0.3),
    (_car(0, 2 * (1 - 1.4 / 1.7)), _car(0, 0), 0.7),
    (_car(5, 5, math.pi / 4, length=2, width=2), _car(5, 5, length=2, width=2), 1 / math.sqrt(2)),
    (_car(-3.1, 2.2, 0.3), _car(-3.1 + 0.7, 2.2, 0.3), 0.6),
]


@pytest.mark.parametrize("det,gt,thr", BOUNDARY_CASES)
def test_threshold_boundary_cases_match_the_reference_float32_corners(det, gt, thr):
    frames = [_frame([det], [0.9], [gt])]
    ours = evaluate(frames, iou_thresholds=(thr,)).results[thr].n_tp
    ref = reference_evaluate(frames, (thr,), corners="torch32")[thr][2]
    assert ours == ref
    ours64 = evaluate(frames, iou_thresholds=(thr,), corner_precision="float64").results[thr].n_tp
    assert ours64 == reference_evaluate(frames, (thr,), corners="float64")[thr][2]


def test_float32_and_float64_corners_differ_on_a_built_boundary_case():
    # IoU = 0.5 in reals; float32 corners give 0.49999998 (FP), exact corners 0.5 (TP).
    frames = [_frame([_car(4.0 / 3.0, 0)], [0.9], [_car(0, 0)])]
    assert evaluate(frames, iou_thresholds=(0.5,)).results[0.5].n_tp == 0
    assert evaluate(frames, iou_thresholds=(0.5,),
                    corner_precision="float64").results[0.5].n_tp == 1


def test_empty_frames_and_frames_without_gt():
    empty = _frame([], [], [])
    rep = evaluate([empty, empty])
    assert (rep.n_frames, rep.n_gt, rep.n_pred) == (2, 0, 0)
    assert rep.ap(0.5) == 0.0 and rep.ap(0.5, "global_sort") == 0.0
    # GT but no predictions anywhere: AP 0, GT counted.
    rep = evaluate([_frame([], [], [_car(0, 0)]), empty])
    assert rep.n_gt == 1 and rep.ap(0.3) == 0.0
    # Predictions only in a frame without GT are all FP.
    rep = evaluate([_frame([_car(0, 0)], [0.9], [_car(0, 0)]), _frame([_car(3, 3)], [0.1], [])])
    assert (rep.results[0.5].n_tp, rep.results[0.5].n_fp) == (1, 1)
    assert rep.ap(0.5) == pytest.approx(1.0)


def test_sort_modes_differ_on_a_constructed_case():
    # Frame A: one GT found with score 0.6. Frame B: no GT, a FP with score 0.95.
    # per_frame: [TP, FP] -> AP 1.0; global_sort: [FP, TP] -> rec [0, 1], prec [0, .5] -> AP 0.5.
    frames = [_frame([_car(0, 0)], [0.6], [_car(0, 0)]), _frame([_car(9, 9)], [0.95], [])]
    rep = evaluate(frames)
    assert rep.ap(0.5, "per_frame") == pytest.approx(1.0)
    assert rep.ap(0.5, "global_sort") == pytest.approx(0.5)
    ref = reference_evaluate(frames)
    assert ref[0.5][:2] == pytest.approx((1.0, 0.5))


def test_ties_in_score_keep_the_reference_order():
    # Same score: the first listed (IoU 0.6) is matched first and takes the GT at 0.5; at 0.7 it
    # is a FP and the second (IoU ~0.9) takes the GT.
    gt = _car(0, 0)
    p_low = _car(1.0, 0)          # IoU = 3*2 / (16 - 6) = 0.6
    p_high = _car(0.2, 0)         # IoU = 3.8*2 / (16 - 7.6) ~ 0.905
    rep = evaluate([_frame([p_low, p_high], [0.5, 0.5], [gt])], iou_thresholds=(0.5, 0.7))
    assert rep.results[0.5].curves["per_frame"].recall.tolist() == [1.0, 1.0]
    assert rep.results[0.7].curves["per_frame"].recall.tolist() == [0.0, 1.0]
    assert rep.ap(0.7) == pytest.approx(0.5)


def test_3d_mode_uses_height_overlap():
    gt = _car(0, 0, z=-1.0, height=2.0)
    det = _car(0, 0, z=0.0, height=2.0)           # half the height: 3D IoU = 1/3
    rep_bev = evaluate([_frame([det], [0.9], [gt])])
    rep_3d = evaluate([_frame([det], [0.9], [gt])], iou_mode="3d")
    assert rep_bev.results[0.7].n_tp == 1
    assert rep_3d.results[0.3].n_tp == 1 and rep_3d.results[0.5].n_tp == 0


def _random_frames(rng, n_frames, max_gt, max_pred, spread):
    frames = []
    for f in range(n_frames):
        k = int(rng.integers(0, max_gt + 1)) if f % 5 else 0      # every 5th frame: no GT
        gt = np.column_stack([
            rng.uniform(-spread, spread, k), rng.uniform(-spread / 3, spread / 3, k),
            rng.uniform(-1.5, -0.5, k), rng.uniform(3.5, 5.0, k), rng.uniform(1.6, 2.2, k),
            rng.uniform(1.3, 2.0, k), rng.uniform(-math.pi, math.pi, k)]).reshape(-1, 7)
        n = int(rng.integers(0, max_pred + 1)) if f % 7 else 0    # every 7th frame: none
        src = gt[rng.integers(0, k, n)] if k else np.zeros((n, 7)) + [0, 0, -1, 4, 2, 1.5, 0]
        pred = src + rng.normal(0, 1, (n, 7)) * [0.6, 0.6, 0.3, 0.3, 0.15, 0.1, 0.2]
        pred[:, 3:6] = np.abs(pred[:, 3:6]) + 0.2
        # a few stray predictions and scores quantized to 0.05 so that ties occur
        stray = rng.random(n) < 0.2
        pred[stray, :2] = rng.uniform(-spread, spread, (int(stray.sum()), 2))
        scores = np.round(rng.uniform(0.1, 1.0, n) * 20) / 20
        frames.append(FrameResult(pred, scores, gt, name=f"f{f}"))
    return frames


@pytest.mark.parametrize("seed,mode,precision,corners", [
    (0, "bev", "float32", "torch32"), (1, "bev", "float64", "float64"),
    (2, "3d", "float32", "torch32"), (3, "bev", "float32", "float64")])
def test_matches_reference_transcription_on_random_frames(seed, mode, precision, corners):
    rng = np.random.default_rng(seed)
    frames = _random_frames(rng, 40, 12, 25, 25.0)
    thresholds = (0.1, 0.3, 0.5, 0.7)
    rep = evaluate(frames, iou_thresholds=thresholds, iou_mode=mode, corner_precision=precision)
    ref = reference_evaluate(frames, thresholds, mode, corners)
    for thr in thresholds:
        r = rep.results[thr]
        ap_pf, ap_gs, n_tp, n_fp = ref[thr]
        assert (r.n_tp, r.n_fp) == (n_tp, n_fp)
        assert r.ap_per_frame == pytest.approx(ap_pf, abs=1e-9)
        assert r.ap_global_sort == pytest.approx(ap_gs, abs=1e-9)
    # the case is not degenerate: TPs and FPs at 0.5, and the two sort modes differ somewhere
    assert rep.results[0.5].n_tp > 20 and rep.results[0.5].n_fp > 20
    assert any(abs(rep.results[t].ap_per_frame - rep.results[t].ap_global_sort) > 1e-6
               for t in thresholds)


def test_many_predictions_per_frame_and_chunking(monkeypatch):
    # > 16 equal scores per frame exercise numpy's non-insertion sort path; a tiny chunk size
    # exercises the frame chunking.
    import v2x_ahd_ros.eval.evaluator as ev

    rng = np.random.default_rng(5)
    frames = _random_frames(rng, 12, 30, 60, 15.0)
    for f in frames:
        f.pred_scores[: len(f.pred_scores) // 2] = 0.5
    monkeypatch.setattr(ev, "_CHUNK_ELEMENTS", 500)
    rep = evaluate(frames)
    ref = reference_evaluate(frames)
    for thr in (0.3, 0.5, 0.7):
        assert rep.ap(thr) == pytest.approx(ref[thr][0], abs=1e-9)
        assert rep.ap(thr, "global_sort") == pytest.approx(ref[thr][1], abs=1e-9)


def test_voc_ap_envelope():
    ap, mrec, mpre = voc_ap(np.array([0.25, 0.25, 0.5, 0.75]), np.array([1.0, 0.5, 0.67, 0.75]))
    assert mrec.tolist() == [0.0, 0.25, 0.25, 0.5, 0.75, 1.0]
    assert mpre.tolist() == [1.0, 1.0, 0.75, 0.75, 0.75, 0.0]
    assert ap == pytest.approx(0.25 * 1.0 + 0.25 * 0.75 + 0.25 * 0.75)


def test_select_gt_keeps_boxes_with_all_corners_inside():
    boxes = np.array([
        _car(0, 0),                    # inside
        _car(138.6, 0),                # corner at x = 140.6 > 140: out (in the grid range)
        _car(138.0, 0),                # corner exactly at x = 140: in (inclusive)
        _car(0, 0, z=0.5),             # top at 1.25 > 1: out
        _car(0, 39.5, yaw=math.pi / 2),  # corner at y = 41.5: out
        _car(0, 0),                    # duplicate id of the first
    ])
    ids = np.array([7, 8, 9, 10, 11, 7])
    sel, idx = select_gt(boxes, ids=ids)
    assert idx.tolist() == [0, 2]
    np.testing.assert_array_equal(sel, boxes[[0, 2]])
    grid = GridSpec(x_range=(-140.8, 140.8), y_range=(-38.4, 38.4), z_range=(-3.0, 1.0))
    _, idx_grid = select_gt(boxes, grid)
    assert idx_grid.tolist() == [0, 1, 2, 5]       # grid range reaches x = 140.8
    _, idx4 = select_gt(boxes, ids=ids, min_corners=4)
    assert idx4.tolist() == [0, 1, 2, 3, 4]        # half the box inside is enough


def test_bad_input_names_the_frame():
    bad = FrameResult(np.zeros((2, 7)), np.zeros(2), np.zeros((0, 7)), name="scene@123")
    with pytest.raises(ValueError, match=r"frame 0 \(scene@123\).*non-positive size"):
        evaluate([bad])
    with pytest.raises(ValueError, match="3 pred_boxes but 2 pred_scores"):
        evaluate([_frame([_car(0, 0)] * 3, [0.1, 0.2], [])])
    with pytest.raises(ValueError, match="iou_mode"):
        evaluate([], iou_mode="axis")


def test_report_dict_is_json_and_labelled():
    frames = [_frame([_car(0, 0)], [0.6], [_car(0, 0)]), _frame([_car(9, 9)], [0.95], [])]
    rep = evaluate(frames)
    d = json.loads(json.dumps(rep.to_dict()))
    assert d["ap"]["per_frame"]["0.5"] == pytest.approx(1.0)
    assert d["ap"]["global_sort"]["0.5"] == pytest.approx(0.5)
    assert d["counts"] == {"frames": 2, "gt": 1, "predictions": 2}
    assert len(d["curves"]["global_sort"]["0.7"]["recall"]) == 2
    table = rep.format_table()
    assert "per_frame" in table and "global_sort" in table and "1.0000" in table


def test_tie_in_iou_goes_to_the_first_ground_truth():
    # The prediction at x=0 has IoU 0.6 with both GTs and takes GT 0 (argmax over the remaining
    # list); the second prediction then only finds GT 1 at IoU 0.29 -> FP. Had the tie gone to
    # GT 1, it would be a TP.
    gts = [_car(-1.0, 0), _car(1.0, 0)]
    frames = [_frame([_car(0.0, 0), _car(-1.2, 0)], [0.9, 0.8], gts)]
    r = evaluate(frames, iou_thresholds=(0.5,)).results[0.5]
    assert (r.n_tp, r.n_fp) == (1, 1)
    assert reference_evaluate(frames, (0.5,))[0.5][2:] == (1, 1)


def test_eval_imports_without_torch_or_rclpy():
    import subprocess
    import sys

    code = ("import sys, v2x_ahd_ros.eval as e; "
            "print(sorted(m for m in ('torch', 'rclpy') if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"
