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
