"""Rotated IoU against shapely, rotated NMS against a brute-force transcription of the peers'."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from shapely.geometry import Polygon

from v2x_ahd_ros.config import GridSpec, HeadConfig
from v2x_ahd_ros.model.iou import box_corners_3d, box_corners_bev, pairwise_iou
from v2x_ahd_ros.model.nms import nms_rotated, nms_rotated_torch
from v2x_ahd_ros.model.postprocess import postprocess


def _poly(box) -> Polygon:
    # Independent corner construction (scalar trigonometry), counter-clockwise.
    x, y, _, length, width, _, yaw = (float(v) for v in box)
    c, s = math.cos(yaw), math.sin(yaw)
    pts = []
    for dx, dy in ((0.5, -0.5), (0.5, 0.5), (-0.5, 0.5), (-0.5, -0.5)):
        lx, ly = dx * length, dy * width
        pts.append((x + lx * c - ly * s, y + lx * s + ly * c))
    return Polygon(pts)


def _shapely_iou(a, b) -> float:
    pa, pb = _poly(a), _poly(b)
    return pa.intersection(pb).area / pa.union(pb).area


def _random_boxes(rng: np.random.Generator, n: int, spread: float) -> np.ndarray:
    return np.column_stack([
        rng.uniform(-spread, spread, n), rng.uniform(-spread, spread, n), rng.uniform(-2, 0, n),
        rng.uniform(0.5, 6.0, n), rng.uniform(0.5, 2.5, n), rng.uniform(1.0, 2.0, n),
        rng.uniform(-math.pi, math.pi, n),
    ])


def test_two_squares_at_45_degrees_overlap_is_a_regular_octagon():
    a = np.array([[10.0, -5.0, 0.0, 2.0, 2.0, 1.0, 0.0]])
    b = np.array([[10.0, -5.0, 0.0, 2.0, 2.0, 1.0, math.pi / 4]])
    inter = 8.0 * (math.sqrt(2.0) - 1.0)            # octagon with inradius 1
    expected = inter / (8.0 - inter)                # = 1/sqrt(2)
    assert pairwise_iou(a, b)[0, 0] == pytest.approx(expected, abs=1e-12)
    assert expected == pytest.approx(1.0 / math.sqrt(2.0), abs=1e-12)


def test_rectangle_and_its_90_degree_rotation_and_3d_overlap():
    a = np.array([[0.0, 0.0, 0.0, 4.0, 2.0, 2.0, 0.3]])
    b = a.copy()
    b[0, 6] += math.pi / 2
    assert pairwise_iou(a, b)[0, 0] == pytest.approx(4.0 / 12.0, abs=1e-12)
    c = a.copy()
    c[0, 2] += 1.0                                   # half the height above
    assert pairwise_iou(a, c, mode="bev")[0, 0] == pytest.approx(1.0, abs=1e-12)
    assert pairwise_iou(a, c, mode="3d")[0, 0] == pytest.approx(0.5 / 1.5, abs=1e-12)


def test_corners_follow_the_peers_order():
    box = np.array([[1.0, 2.0, 0.5, 4.0, 2.0, 1.0, math.pi / 2]])
    bev = box_corners_bev(box)[0]
    np.testing.assert_allclose(bev, [[2.0, 4.0], [0.0, 4.0], [0.0, 0.0], [2.0, 0.0]], atol=1e-12)
    c3 = box_corners_3d(box)[0]
    np.testing.assert_allclose(c3[:4, 2], 0.0)
    np.testing.assert_allclose(c3[4:, 2], 1.0)


def test_pairwise_iou_matches_shapely_on_random_boxes():
    rng = np.random.default_rng(1)
    a = _random_boxes(rng, 60, 6.0)
    b = _random_boxes(rng, 50, 6.0)
    b[:5] = a[:5]                                   # identical boxes
    b[5:10] = a[5:10]
    b[5:10, 6] += math.pi / 2                       # same centre, turned
    b[10:15] = a[10:15]
    b[10:15, 3:5] *= 0.5                            # contained
    got = pairwise_iou(a, b)
    ref = np.array([[_shapely_iou(p, q) for q in b] for p in a])
    assert (ref > 0).sum() > 300                    # the case really has overlaps
    np.testing.assert_allclose(got, ref, atol=1e-10, rtol=0)


def _reference_nms(boxes: np.ndarray, scores: np.ndarray, thr: float, top: int) -> list[int]:
    """Loop transcription of the peers' nms_rotated (shapely, float32 IoU, strict '>')."""
    polys = [_poly(b) for b in boxes]
    ixs = scores.argsort()[::-1][:top]
    pick = []
    while len(ixs) > 0:
        i = ixs[0]
        pick.append(int(i))
        rest = ixs[1:]
        iou = np.array([polys[i].intersection(polys[j]).area / polys[i].union(polys[j]).area
                        for j in rest], dtype=np.float32)
        remove = np.where(iou > thr)[0] + 1
        ixs = np.delete(ixs, remove)
        ixs = np.delete(ixs, 0)
    return pick


@pytest.mark.parametrize("seed,thr,top", [(0, 0.15, 1000), (1, 0.3, 1000), (2, 0.01, 40)])
def test_nms_matches_brute_force_reference(seed, thr, top):
    rng = np.random.default_rng(seed)
    boxes = _random_boxes(rng, 120, 5.0)             # dense: long suppression chains
    scores = rng.uniform(0, 1, 120).astype(np.float32)
    scores[::7] = scores[3]                          # ties in score
    got = nms_rotated(boxes, scores, thr, top)
    ref = _reference_nms(boxes, scores, thr, top)
    assert len(ref) < len(boxes)
    assert got.tolist() == ref


def test_nms_torch_entry_point_and_empty_input():
    rng = np.random.default_rng(3)
    boxes = _random_boxes(rng, 30, 3.0)
    scores = rng.uniform(0, 1, 30)
    keep = nms_rotated_torch(torch.from_numpy(boxes).float(), torch.from_numpy(scores).float(), 0.2)
    assert keep.dtype == torch.int64
    assert keep.tolist() == nms_rotated(boxes, scores.astype(np.float32), 0.2).tolist()
    assert nms_rotated(np.zeros((0, 7)), np.zeros(0), 0.2).shape == (0,)


def test_nms_is_not_axis_aligned():
    # Two thin boxes crossing as an X: axis-aligned IoU would be 1, polygon IoU is small.
    a = [0.0, 0.0, -1.0, 6.0, 0.5, 1.5, math.pi / 4]
    b = [0.0, 0.0, -1.0, 6.0, 0.5, 1.5, -math.pi / 4]
    keep = nms_rotated(np.array([a, b]), np.array([0.9, 0.8]), 0.15)
    assert keep.tolist() == [0, 1]


def test_postprocess_filters_in_the_peers_order():
    grid = GridSpec(x_range=(-20.0, 20.0), y_range=(-10.0, 10.0), z_range=(-3.0, 1.0))
    cfg = HeadConfig(score_threshold=0.27, nms_iou=0.15, pre_nms_top_k=1000, max_detections=3,
                     max_box_extent=6.0)
    car = [0.0, 0.0, -1.0, 4.0, 1.8, 1.5, 0.0]
    boxes = np.array([
        car,                                         # 0 kept (best)
        [0.3, 0.0, -1.0, 4.0, 1.8, 1.5, 0.05],       # 1 suppressed by 0 (NMS)
        [5.0, 5.0, -1.0, 4.0, 1.8, 1.5, 0.0],        # 2 score 0.27 exactly: not > threshold
        [5.0, -5.0, -1.0, 7.0, 1.8, 1.5, 0.0],       # 3 too long
        [-5.0, 5.0, 0.5, 4.0, 1.8, 1.5, 0.0],        # 4 top above z_max
        [19.0, 0.0, -1.0, 4.0, 1.8, 1.5, 0.0],       # 5 corner beyond x_max
        [-10.0, 0.0, -1.0, 5.8, 2.4, 1.5, 0.5],      # 6 l, w < 6 but rotated x extent > 6
        [10.0, 5.0, -1.0, 4.0, 1.8, 1.5, 1.0],       # 7 kept
        [10.0, -5.0, -1.0, 4.0, 1.8, 1.5, 1.0],      # 8 kept
        [-10.0, -5.0, -1.0, 4.0, 1.8, 1.5, 1.0],     # 9 dropped by max_detections=3
    ])
    scores = np.array([0.9, 0.8, 0.27, 0.95, 0.95, 0.95, 0.95, 0.7, 0.6, 0.5])
    out_b, out_s = postprocess(boxes, scores, cfg, grid)
    np.testing.assert_array_equal(out_s, [0.9, 0.7, 0.6])
    np.testing.assert_array_equal(out_b, boxes[[0, 7, 8]])
    _, s_lw = postprocess(boxes, scores, cfg, grid, extent_mode="lw")
    assert s_lw[0] == 0.95                           # box 6 passes the l/w variant
    tb, ts = postprocess(torch.from_numpy(boxes).float(), torch.from_numpy(scores).float(),
                         cfg, grid)
    assert isinstance(tb, torch.Tensor) and tb.shape == (3, 7)
    np.testing.assert_allclose(ts.numpy(), [0.9, 0.7, 0.6], rtol=1e-6)
