"""Evaluator protocols: trucks and buses kept (v2), per-class recall, don't care, the ego box."""

from __future__ import annotations

import numpy as np
import pytest

from v2x_ahd_ros.eval.evaluator import (
    PEERS_GT_RANGE,
    PROTOCOLS,
    FrameResult,
    evaluate,
    protocol_frame,
)
from v2x_ahd_ros.model.ego_footprint import (
    cover_fraction,
    footprint_box,
    on_footprint,
    split_on_footprint,
)

# Height-normalized ego frame: ground at -1.8.
CAR = [12.0, 3.0, -1.05, 4.5, 1.9, 1.5, 0.3]
TRUCK = [25.0, -6.0, 0.2, 10.0, 2.5, 4.0, 0.8]      # 4 m tall: top at +2.2
BUS = [-30.0, 10.0, -0.2, 13.0, 2.55, 3.2, 2.0]     # 13 m long
PED = [6.0, -3.0, -0.9, 0.6, 0.6, 1.8, 0.0]
GT = np.array([CAR, TRUCK, BUS, PED])
CLASSES = ["car", "truck", "bus", "pedestrian"]


def _frame(pred: np.ndarray, protocol: str, **kw) -> FrameResult:
    return protocol_frame(pred, np.linspace(0.9, 0.5, len(pred)), GT, protocol=protocol,
                          gt_classes=CLASSES, **kw)


def test_v2_keeps_trucks_and_buses_and_prints_recall_per_class() -> None:
    pred = np.array([CAR, TRUCK, BUS])
    fr = _frame(pred, "v2")
    assert fr.gt_classes == ["car", "truck", "bus"] and len(fr.gt_boxes) == 3
    rep = evaluate([fr], protocol="v2")
    assert rep.n_gt == 3 and rep.ap(0.7) == pytest.approx(1.0)
    for c in ("car", "truck", "bus"):
        assert rep.class_recall(c, 0.7) == 1.0
    table = rep.format_table()
    assert "recall truck (1 GT)" in table and "recall bus (1 GT)" in table
    assert "protocol v2" in table
    d = rep.to_dict()
    assert d["recall_per_class"]["bus"] == {"gt": 1, "0.3": 1.0, "0.5": 1.0, "0.7": 1.0}


def test_opencood_protocol_keeps_todays_range_and_filters() -> None:
    assert PROTOCOLS["opencood"].eval_range == PEERS_GT_RANGE
    fr = _frame(np.array([CAR, TRUCK, BUS]), "opencood")
    # the 4 m truck and the 3.2 m bus stick out of z <= 1 (1 m above the sensor, 2.8 m above
    # the ground); the pedestrian is GT as given (the published protocol has no classes)
    assert fr.gt_classes == ["car", "pedestrian"]
    rep = evaluate([fr], protocol="opencood")
    assert rep.n_gt == 2 and rep.results[0.5].n_fp == 2          # the truck and bus detections
    assert rep.class_recall("pedestrian", 0.5) == 0.0


def test_a_missed_bus_shows_in_its_class_recall() -> None:
    rep = evaluate([_frame(np.array([CAR, TRUCK]), "v2")])
    assert rep.class_recall("bus", 0.5) == 0.0 and rep.class_recall("truck", 0.5) == 1.0
    assert rep.ap(0.5) == pytest.approx(2 / 3)


def test_detection_on_a_pedestrian_is_neither_tp_nor_fp() -> None:
    on_ped = np.array(PED) + [0.3, 0.0, -0.1, 3.6, 1.2, -0.3, 0.0]   # a car-sized box over it
    far = [40.0, 20.0, -1.0, 4.5, 1.9, 1.5, 0.0]                   # a plain false positive
    pred = np.array([CAR, on_ped, far])
    rep = evaluate([_frame(pred, "v2")])
    assert rep.results[0.5].n_tp == 1 and rep.results[0.5].n_fp == 1
    assert rep.n_dontcare_ignored[0.5] == 1
    # without the don't-care rule (opencood: the pedestrian is GT) it is a FP at IoU 0.5
    old = evaluate([_frame(pred, "opencood")])
    assert old.results[0.5].n_fp == 2 and old.n_dontcare_ignored[0.5] == 0


def test_predictions_on_the_ego_box_are_counted() -> None:
    ego = np.array([[0.0, 0.0, -1.05, 4.6, 1.9, 1.5, 0.0]])
    pred = np.array([CAR, [0.2, 0.1, -1.0, 4.4, 1.8, 1.5, 0.05]])
    rep = evaluate([_frame(pred, "v2", ego_box=ego)])
    assert rep.n_on_ego == 1 and "ego's own vehicle: 1" in rep.format_table()


def test_unknown_protocol_and_bad_classes_are_refused() -> None:
    with pytest.raises(ValueError, match="unknown evaluation protocol 'kitti'"):
        protocol_frame(np.zeros((0, 7)), np.zeros(0), GT, protocol="kitti")
    with pytest.raises(ValueError, match="4 gt_boxes but 2 classes"):
        protocol_frame(np.zeros((0, 7)), np.zeros(0), GT, gt_classes=["car", "bus"])
    with pytest.raises(ValueError, match="gt_classes"):
        evaluate([FrameResult(np.zeros((0, 7)), np.zeros(0), GT, gt_classes=["car"])])


# -- the ego footprint filter ------------------------------------------------------------------


class _Head:
    ego_footprint_lw = (4.8, 2.0)
    ego_footprint_xy = (0.0, 0.0)


def test_footprint_filter_drops_a_box_on_the_ego_and_keeps_neighbours() -> None:
    fp = footprint_box(_Head())
    boxes = np.array([
        [0.3, 0.1, -1.0, 4.4, 1.8, 1.5, 0.1],     # on the ego
        [0.0, 2.3, -1.0, 4.6, 1.9, 1.5, 0.0],     # next lane, 0.35 m gap
        [5.2, 0.0, -1.0, 4.6, 1.9, 1.5, 0.0],     # right in front, 0.5 m gap
        [2.5, 1.4, -1.0, 4.6, 1.9, 1.5, 0.6],     # a badly placed box half over the ego
    ])
    assert on_footprint(boxes, fp, 0.2).tolist() == [True, False, False, True]
    keep, dropped = split_on_footprint(boxes, fp, 0.2)
    assert keep.tolist() == [1, 2] and dropped == 2
    assert split_on_footprint(boxes, None)[1] == 0
    assert footprint_box(type("Off", (), {"ego_footprint_lw": (0.0, 0.0),
                                          "ego_footprint_xy": (0.0, 0.0)})()) is None


def test_cover_fraction_is_intersection_over_the_smaller_box() -> None:
    a = np.array([[0.0, 0.0, 0.0, 4.0, 2.0, 1.0, 0.0]])
    b = np.array([[1.0, 0.0, 0.0, 2.0, 2.0, 1.0, 0.0], [10.0, 0.0, 0.0, 2.0, 2.0, 1.0, 0.0]])
    np.testing.assert_allclose(cover_fraction(a, b), [[1.0, 0.0]])
    c = np.array([[0.0, 0.0, 0.0, 4.0, 2.0, 1.0, np.pi / 2]])   # a cross: 2 x 2 overlap
    np.testing.assert_allclose(cover_fraction(a, c), [[0.5]])


def test_frames_carry_the_ids_of_the_gt_they_keep() -> None:
    ids = np.array([7, 8, 9, 10])
    v2 = _frame(np.zeros((0, 7)), "v2", gt_ids=ids)
    assert v2.gt_ids.tolist() == [7, 8, 9]                 # the pedestrian is don't-care in v2
    oc = _frame(np.zeros((0, 7)), "opencood", gt_ids=ids)
    assert oc.gt_ids.tolist() == [7, 10]                   # truck and bus out of the z range
    assert _frame(np.zeros((0, 7)), "v2").gt_ids is None
