"""Rotated IoU on collinear and touching edges (same-heading pairs) against shapely, both corner
precisions, and NMS removing same-heading duplicates that a vertex-dropping IoU kept."""

from __future__ import annotations

import math

import numpy as np
import pytest
from shapely.geometry import Polygon

from v2x_ahd_ros.model.iou import (
    box_geometry,
    convex_quad_intersection_area,
    geometry_iou,
    paired_iou,
)
from v2x_ahd_ros.model.nms import nms_rotated


def _same_heading_pairs(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """b = a shifted along a's own axes by fractions of its size: edges collinear or touching."""
    yaw = rng.uniform(-math.pi, math.pi, n)
    a = np.column_stack([
        rng.uniform(-80, 80, n), rng.uniform(-80, 80, n), np.zeros(n),
        rng.choice([2.0, 4.0, 4.5, 0.8], n), rng.choice([1.0, 1.8, 2.0, 0.6], n), np.ones(n), yaw,
    ])
    kx = rng.choice([0.0, 0.1, 0.25, 0.5, 1.0, -0.5], n)   # 1.0: end faces touch
    ky = rng.choice([0.0, 0.5, 1.0, -0.25], n)             # 1.0: long sides touch
    dx, dy = kx * a[:, 3], ky * a[:, 4]
    b = a.copy()
    b[:, 0] += dx * np.cos(yaw) - dy * np.sin(yaw)
    b[:, 1] += dx * np.sin(yaw) + dy * np.cos(yaw)
    return a, b


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_same_heading_pairs_match_shapely(precision: str) -> None:
    a, b = _same_heading_pairs(np.random.default_rng(7), 3000)
    ca, aa, za = box_geometry(a, precision)
    cb, ab, zb = box_geometry(b, precision)
    ours = geometry_iou(ca, aa, za, cb, ab, zb)
    ref = np.empty(len(a))
    for i in range(len(a)):   # shapely on the very same corners (reference only, not hot path)
        pa, pb = Polygon(ca[i]), Polygon(cb[i])
        ref[i] = pa.intersection(pb).area / pa.union(pb).area
    err = np.abs(ours - ref)
    assert err.max() < 1e-9, (precision, err.max(), a[err.argmax()], b[err.argmax()])


def test_touching_and_identical_boxes_exact() -> None:
    yaw = np.linspace(-math.pi, math.pi, 97)
    n = len(yaw)
    a = np.column_stack([np.full(n, 37.3), np.full(n, -61.9), np.zeros(n), np.full(n, 4.5),
                         np.full(n, 1.9), np.ones(n), yaw])
    touch = a.copy()   # shifted by exactly one length along the heading: edge contact only
    touch[:, 0] += 4.5 * np.cos(yaw)
    touch[:, 1] += 4.5 * np.sin(yaw)
    assert np.all(paired_iou(a, touch) < 1e-9)
    np.testing.assert_allclose(paired_iou(a, a), 1.0, atol=1e-12)
    half = a.copy()    # half a width sideways: IoU 1/3 exactly
    half[:, 0] -= 0.95 * np.sin(yaw)
    half[:, 1] += 0.95 * np.cos(yaw)
    np.testing.assert_allclose(paired_iou(a, half), 1.0 / 3.0, atol=1e-12)


def test_degenerate_quads_give_zero_not_nan() -> None:
    q = np.array([[[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]])
    point = np.zeros((1, 4, 2))            # a zero-size box
    assert convex_quad_intersection_area(q, point)[0] == 0.0
    assert convex_quad_intersection_area(point, q)[0] == 0.0
    assert convex_quad_intersection_area(np.zeros((0, 4, 2)), np.zeros((0, 4, 2))).shape == (0,)


def test_nms_removes_same_heading_duplicates() -> None:
    # 400 cars on a 20 m lattice, each with a duplicate 0.5 m ahead along its heading (IoU 0.8).
    rng = np.random.default_rng(3)
    n = 400
    gx, gy = np.meshgrid(np.arange(20) * 20.0 - 190.0, np.arange(20) * 20.0 - 190.0)
    yaw = rng.uniform(-math.pi, math.pi, n)
    a = np.column_stack([gx.ravel() + rng.uniform(-3, 3, n), gy.ravel() + rng.uniform(-3, 3, n),
                         np.zeros(n), np.full(n, 4.5), np.full(n, 2.0), np.ones(n), yaw])
    dup = a.copy()
    dup[:, 0] += 0.5 * np.cos(yaw)
    dup[:, 1] += 0.5 * np.sin(yaw)
    np.testing.assert_allclose(paired_iou(a, dup), 0.8, atol=1e-12)
    boxes = np.concatenate([a, dup])
    scores = np.concatenate([np.full(n, 0.9), np.full(n, 0.6)])
    keep = nms_rotated(boxes, scores, iou_threshold=0.5, top_k=None)
    assert len(keep) == n
    assert np.all(keep < n)      # every duplicate (lower score) suppressed by its original
