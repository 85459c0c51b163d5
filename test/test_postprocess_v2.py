"""Post-merge wiring: the ego-footprint filter in post-processing, ``v2x-ahd-eval --protocol``."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from v2x_ahd_ros.config import load_config
from v2x_ahd_ros.eval.cli import main as eval_main
from v2x_ahd_ros.model.postprocess import postprocess

ROOT = Path(__file__).resolve().parents[1]
V2 = load_config(ROOT / "config" / "compact_v2.yaml")
BOXES = np.array([
    [0.2, 0.0, -1.0, 4.4, 1.8, 1.5, 0.05],      # the ego's own car, seen by a neighbour
    [0.0, 2.4, -1.0, 4.5, 1.9, 1.5, 0.0],       # the car in the next lane
    [20.0, -5.0, 0.2, 10.0, 2.5, 4.0, 0.7],     # a 4 m tall truck at 40 deg
    [-30.0, 10.0, -0.2, 13.0, 2.55, 3.2, 0.8],  # a 13 m bus at 45 deg
])
SCORES = np.array([0.9, 0.8, 0.7, 0.6])


def test_postprocess_drops_and_counts_boxes_on_the_ego_footprint() -> None:
    stats: dict[str, int] = {}
    b, s = postprocess(BOXES, SCORES, V2.head, V2.grid, stats=stats)
    assert s.tolist() == [0.8, 0.7, 0.6] and stats == {"on_ego_footprint": 1}
    # a roadside unit has no own car; the old config has no footprint (and drops truck + bus)
    assert len(postprocess(BOXES, SCORES, V2.head, V2.grid, ego_vehicle=False)[0]) == 4
    old = load_config(ROOT / "config" / "compact.yaml")
    assert postprocess(BOXES, SCORES, old.head, old.grid)[1].tolist() == [0.9, 0.8]
    off = dataclasses.replace(V2.head, ego_footprint_lw=(0.0, 0.0))
    assert len(postprocess(BOXES, SCORES, off, V2.grid)[0]) == 4


def test_torch_path_filters_the_same() -> None:
    import torch

    b, s = postprocess(torch.tensor(BOXES, dtype=torch.float32),
                       torch.tensor(SCORES, dtype=torch.float32), V2.head, V2.grid)
    assert isinstance(b, torch.Tensor) and len(b) == 3


@pytest.mark.parametrize("protocol", ["v2", "opencood"])
def test_eval_cli_protocol_flag_prints_recall_per_class(protocol: str, capsys) -> None:
    args = ["--checkpoint", str(ROOT / "checkpoints" / "compact.pt"),
            "--bags", str(ROOT / "bags" / "sample_train_000"), "--max-frames", "3",
            "--protocol", protocol]
    assert eval_main(args) == 0
    out = capsys.readouterr().out
    assert f"protocol {protocol}" in out and "recall car" in out
    # the sample's buses (3.2 m tall) are ground truth in v2 only
    assert ("recall bus" in out) == (protocol == "v2")
    assert "predictions on the ego's own vehicle" in out


def test_model_predict_drops_the_ego_car_for_vehicle_egos_only() -> None:
    import torch

    from v2x_ahd_ros.model.detector import V2XAHD
    from v2x_ahd_ros.model.head import HeadOutput

    model = V2XAHD(V2, with_teacher=False)
    gt = torch.tensor(BOXES[:2], dtype=torch.float32)           # the ego's car + its neighbour
    t = model.targets([gt])
    h, w = V2.feature_hw
    a = V2.anchors.num_anchors
    cls = ((t.labels[0] == 1).float() * 40 - 20).view(1, h, w, a).permute(0, 3, 1, 2)
    reg = t.reg[0].view(1, h, w, a * 7).permute(0, 3, 1, 2)
    dr = torch.nn.functional.one_hot(t.dir[0], 2).float().view(1, h, w, a * 2) * 10
    head = HeadOutput(cls.contiguous(), reg.contiguous(), dr.permute(0, 3, 1, 2).contiguous())
    stats: dict[str, int] = {}
    car = model.predict(head, stats=stats)[0]
    assert len(car) == 1 and abs(float(car.boxes[0, 1]) - 2.4) < 1e-3
    assert stats["on_ego_footprint"] >= 1
    rsu = model.predict(head, ego_vehicle=[False])[0]
    assert len(rsu) == 2


def _head_with_boxes(model, boxes: np.ndarray):
    """A head output whose decoded boxes are exactly ``boxes`` (the positive anchors of their
    targets, score ~1): post-processing, not a trained model, is under test."""
    import torch

    from v2x_ahd_ros.model.head import HeadOutput

    t = model.targets([torch.tensor(boxes, dtype=torch.float32)])
    h, w = V2.feature_hw
    a = V2.anchors.num_anchors
    cls = ((t.labels[0] == 1).float() * 40 - 20).view(1, h, w, a).permute(0, 3, 1, 2)
    reg = t.reg[0].view(1, h, w, a * 7).permute(0, 3, 1, 2)
    dr = torch.nn.functional.one_hot(t.dir[0], 2).float().view(1, h, w, a * 2) * 10
    return HeadOutput(cls.contiguous(), reg.contiguous(), dr.permute(0, 3, 1, 2).contiguous())


@pytest.mark.parametrize("agent_type", [0, 1])
def test_ego_stages_take_the_ego_type_from_the_ego_input(agent_type: int) -> None:
    """Intermediate / none / ModelRunner.fuse_detect: the ego's agent type in EgoInput decides;
    a vehicle ego drops (and counts) the box at its origin, a roadside unit keeps it."""
    import torch

    from v2x_ahd_ros.model.detector import V2XAHD
    from v2x_ahd_ros.model.stages import EgoInput

    model = V2XAHD(V2, with_teacher=False).eval()
    stats: dict[str, int] = {}
    stages = {s.name: s.fn for s in model.ego_stages(stats=stats)}
    inp = EgoInput(torch.zeros(2, *model.wire_shape), torch.tensor([2]),
                   torch.eye(4).expand(2, 4, 4), torch.tensor([agent_type, 0]))
    with torch.no_grad():
        stages["decode"](inp)                     # the real decode stage reads the ego's type
        dets = stages["postprocess"](_head_with_boxes(model, BOXES[:2]))[0]
    origin = (dets.boxes[:, :2].norm(dim=1) < 0.5).any().item()
    assert origin == (agent_type == 1) and len(dets) == (2 if agent_type == 1 else 1)
    # counted before NMS: every positive anchor of the ego's car is one dropped candidate
    assert (stats.get("on_ego_footprint", 0) >= 1) == (agent_type == 0)


def test_early_stages_skip_the_footprint_for_a_roadside_ego() -> None:
    import torch

    from v2x_ahd_ros.model.detector import V2XAHD

    model = V2XAHD(V2, with_teacher=False).eval()
    head = _head_with_boxes(model, BOXES[:2])
    for veh, n in ((True, 1), (False, 2)):
        stats: dict[str, int] = {}
        post = model.early_stages(ego_vehicle=[veh], stats=stats)[-1]
        assert post.name == "postprocess"
        with torch.no_grad():
            assert len(post.fn(head)[0]) == n
        assert (stats.get("on_ego_footprint", 0) >= 1) == veh


def test_late_combine_keeps_a_roadside_egos_origin_and_counts_a_vehicles() -> None:
    """Late fusion's ego side (no model): a neighbour's box on the ego's origin is the ego's
    own car for a vehicle ego (dropped, counted in the timings' counts for diagnostics), a
    real object for a roadside unit (kept)."""
    from v2x_ahd_ros.model.stages import Timings
    from v2x_ahd_ros.strategy import get_strategy
    from v2x_ahd_ros.strategy.base import Contribution

    late = get_strategy("late")
    T = np.stack([np.eye(4), np.eye(4)])
    T[1, 0, 3] = 10.0                              # the neighbour 10 m ahead saw both boxes
    nb = BOXES[:2].copy()
    nb[:, 0] -= 10.0
    nb[:, 2] += V2.grid.ref_sensor_height - 1.8    # true frames: both sensors at 1.8 m
    for ego_type, n, dropped in ((0, 1, 1), (1, 2, 0)):
        group = [Contribution("ego", 0, np.eye(4), (np.zeros((0, 7)), np.zeros(0)),
                              agent_type=ego_type),
                 Contribution("cav_1", 0, np.eye(4), (nb, SCORES[:2]))]
        tm = Timings()
        boxes, scores = late.combine(None, V2, group, T, 1.8, tm)
        assert len(boxes) == n and tm.counts.get("on_ego_footprint", 0) == dropped
        assert (np.linalg.norm(boxes[:, :2], axis=1) < 0.5).any() == (ego_type == 1)


# Measured on validation (val_006_cross, ego cav_0, late fusion): an 11.4 m false positive that
# covers 0.22 of that ego's own 4.50 x 2.15 m car but 0.20 of the configured 4.8 x 2.0 m
# footprint, so the configured filter kept it and the evaluator counted it on the ego.
EGO_CAR = np.array([[0.0, 0.0, -0.78, 4.5, 2.15, 2.04, 0.0]])
OVERLAPPING = np.array([[-3.15, 4.19, -0.02, 11.39, 2.83, 3.53, 2.5]])


def test_recorded_footprint_replaces_the_configured_one() -> None:
    from v2x_ahd_ros.model.ego_footprint import cover_fraction, footprint_box

    assert cover_fraction(OVERLAPPING, EGO_CAR)[0, 0] > V2.head.ego_overlap
    assert cover_fraction(OVERLAPPING, footprint_box(V2.head))[0, 0] <= V2.head.ego_overlap
    s = np.array([0.9])
    assert len(postprocess(OVERLAPPING, s, V2.head, V2.grid)[0]) == 1
    stats: dict[str, int] = {}
    assert len(postprocess(OVERLAPPING, s, V2.head, V2.grid, footprint=EGO_CAR,
                           stats=stats)[0]) == 0
    assert stats == {"on_ego_footprint": 1}
    # the configured filter still switches it: a roadside unit, or a config without footprint
    assert len(postprocess(OVERLAPPING, s, V2.head, V2.grid, ego_vehicle=False,
                           footprint=EGO_CAR)[0]) == 1
    off = dataclasses.replace(V2.head, ego_footprint_lw=(0.0, 0.0))
    assert len(postprocess(OVERLAPPING, s, off, V2.grid, footprint=EGO_CAR)[0]) == 1


def test_offline_paths_take_each_egos_recorded_box() -> None:
    """The batch's ego boxes become per-sample footprints (none: the configured one), and the
    ego stages (intermediate, none), the early stages and late fusion's merge all filter with
    them."""
    import torch

    from v2x_ahd_ros.data.dataset import CoopBatch
    from v2x_ahd_ros.model.detector import V2XAHD
    from v2x_ahd_ros.model.stages import EgoInput
    from v2x_ahd_ros.strategy.base import recorded_footprints
    from v2x_ahd_ros.strategy.late import merge_boxes

    def batch(ego_boxes: list) -> CoopBatch:
        return CoopBatch(points=torch.zeros(0, 5), record_len=torch.tensor([1, 1]),
                         T_ego_agent=torch.eye(4).expand(2, 4, 4), fused_points=torch.zeros(0, 5),
                         gt_boxes=[], gt_ids=[], agent_types=torch.tensor([0, 0]),
                         ego_boxes=ego_boxes)

    assert recorded_footprints(batch([])) is None
    assert recorded_footprints(batch([torch.zeros(0, 7), torch.zeros(0, 7)])) is None
    fps = recorded_footprints(batch([torch.zeros(0, 7), torch.tensor(EGO_CAR)]))
    assert fps[0] is None and np.allclose(fps[1], EGO_CAR)

    model = V2XAHD(V2, with_teacher=False).eval()
    head = _head_with_boxes(model, OVERLAPPING)
    for fp, n in ((None, 1), (EGO_CAR, 0)):
        per_sample = None if fp is None else [fp]
        stages = {s.name: s.fn for s in model.ego_stages()}
        inp = EgoInput(torch.zeros(1, *model.wire_shape), torch.tensor([1]), torch.eye(4)[None],
                       torch.tensor([0]), None, per_sample)
        with torch.no_grad():
            stages["decode"](inp)
            assert len(stages["postprocess"](head)[0]) == n
            early = model.early_stages(footprints=per_sample)[-1]
            assert len(early.fn(head)[0]) == n
        T = np.stack([np.eye(4), np.eye(4)])
        T[1, 0, 3] = 10.0                          # a neighbour 10 m ahead saw the box
        seen = OVERLAPPING.copy()
        seen[:, 0] -= 10.0
        boxes, _ = merge_boxes([(np.zeros((0, 7)), np.zeros(0)), (seen, np.array([0.9]))], T,
                               V2.head, V2.grid, footprint=fp)
        assert len(boxes) == n


def test_node_footprint_parameters_replace_the_checkpoints() -> None:
    """A team's car is not the checkpoint's: the nodes' footprint_* parameters set it in the
    runner (weights and model id unchanged), and the filter then drops what lies on that car."""
    import types

    import torch

    from v2x_ahd_ros.runtime.model_runner import ModelRunner
    from v2x_ahd_ros.runtime.params import FusionNodeParams, footprint_of

    ckpt = ROOT / "checkpoints" / "compact_v2.pt"
    assert footprint_of(FusionNodeParams(ego_id="cav_0", checkpoint=str(ckpt))) is None
    car = footprint_of(types.SimpleNamespace(footprint_length=4.5, footprint_width=2.15,
                                             footprint_center_x=0.0, footprint_center_y=0.0))
    assert car == (4.5, 2.15, 0.0, 0.0)
    with pytest.raises(ValueError, match="footprint_width"):
        footprint_of(types.SimpleNamespace(footprint_length=4.5, footprint_width=0.0,
                                           footprint_center_x=0.0, footprint_center_y=0.0))
    stored = ModelRunner.from_checkpoint(ckpt, device="cpu")
    mine = ModelRunner.from_checkpoint(ckpt, device="cpu", ego_footprint=car)
    assert mine.model_id == stored.model_id
    assert mine.cfg.head.ego_footprint_lw == (4.5, 2.15) == mine.model.cfg.head.ego_footprint_lw
    assert stored.cfg.head.ego_footprint_lw == (4.8, 2.0)
    for runner, n in ((stored, 1), (mine, 0)):
        head = _head_with_boxes(runner.model, OVERLAPPING)
        with torch.no_grad():
            assert len(runner.model.predict(head)[0]) == n
