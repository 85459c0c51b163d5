"""The same scene rotated by 45 degrees keeps its recall (v2 anchors, targets, decode, filters).

What this proves, and what not: an oracle head outputs exactly its training targets (score 1 on
the positive anchors, the encoded residuals and direction bins of their matched GT box); the
boxes go through the model's decode (``V2XAHD.decode``: residual decoding + direction
classifier) and post-processing (score, extent and z filters, rotated NMS), then the v2
evaluation protocol. So recall here is bounded by the anchor set, the target assignment and
the post-processing limits, i.e. by everything in the detection pipeline except what the
network learns. On a real scene (the committed test bag: cars, vans, trucks, buses, a roadside
unit) and on that scene rotated by 45 degrees about the ego, v2 keeps recall@0.7 within 0.05
(here: 1.0 both); the old compact config (anchors at 0/90 deg, 6 m extent limit, z range up to
+1 m) loses its buses and trucks. It does not prove that a trained network is heading-invariant:
that is measured on the validation split (issue 8's heading-bucket recall), not in a unit test.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from v2x_ahd_ros.config import Config, load_config
from v2x_ahd_ros.data.dataset import CoopDataset
from v2x_ahd_ros.eval.evaluator import evaluate, protocol_frame
from v2x_ahd_ros.model.detector import V2XAHD
from v2x_ahd_ros.model.head import HeadOutput
from v2x_ahd_ros.model.postprocess import postprocess
from v2x_ahd_ros.train.augment import Augmenter, label_radius

ROOT = Path(__file__).resolve().parents[1]
BAGS = [ROOT / "bags" / "sample_test_000", ROOT / "bags" / "sample_train_000"]
# The sample scenes have buses but no truck inside the compact grid: every sample also gets a
# 4 m tall, 10 m truck and a 13 m bus at odd headings (height-normalized: ground at -1.8).
EXTRA = np.array([[14.0, -9.0, 0.2, 10.0, 2.5, 4.0, 0.5],
                  [-30.0, 12.0, -0.2, 13.0, 2.55, 3.2, 2.6]])


def _oracle_head(model: V2XAHD, gt: np.ndarray) -> HeadOutput:
    """Head maps that reproduce the training targets of ``gt`` exactly."""
    t = model.targets([torch.as_tensor(gt, dtype=torch.float32)])
    h, w = model.cfg.feature_hw
    a = model.cfg.anchors.num_anchors
    pos = (t.labels[0] == 1).float()
    cls = (pos * 40.0 - 20.0).view(1, h, w, a).permute(0, 3, 1, 2)
    reg = t.reg[0].view(1, h, w, a * 7).permute(0, 3, 1, 2)
    dr = torch.nn.functional.one_hot(t.dir[0], 2).float().view(1, h, w, a * 2) * 10.0
    return HeadOutput(cls.contiguous(), reg.contiguous(), dr.permute(0, 3, 1, 2).contiguous())


def _recall(cfg: Config, samples: list, threshold: float = 0.7) -> tuple[float, dict]:
    model = V2XAHD(cfg, with_teacher=False)
    frames = []
    for s in samples:
        boxes, scores = model.decode(_oracle_head(model, s.gt_boxes))
        b, sc = postprocess(boxes[0], scores[0], cfg.head, cfg.grid)
        frames.append(protocol_frame(b.double().numpy(), sc.numpy(), s.gt_boxes,
                                     gt_classes=s.gt_classes, protocol="v2",
                                     eval_range=[*cfg.grid.x_range[:1], cfg.grid.y_range[0], -3,
                                                 cfg.grid.x_range[1], cfg.grid.y_range[1], 3]))
    rep = evaluate(frames, (threshold,), protocol="v2")
    matched = rep.results[threshold].n_tp
    return matched / max(rep.n_gt, 1), {c: rep.class_recall(c, threshold) for c in rep.per_class}


def _load(cfg: Config) -> list:
    ds = CoopDataset(BAGS, cfg.grid, cfg.data.comm_range, egos="all",
                     label_radius=label_radius(cfg.grid, cfg.train), keep_ego_box=False)
    out = []
    for k in range(0, len(ds), 14):      # a few frames, every ego (cars and the roadside unit)
        s = ds[k]
        s.gt_boxes = np.concatenate([s.gt_boxes, EXTRA])
        s.gt_ids = np.concatenate([s.gt_ids, [-1, -2]])
        s.gt_classes = [*s.gt_classes, "truck", "bus"]
        out.append(s)
    return out


def _rotated(cfg: Config, samples: list, theta: float) -> list:
    return [Augmenter(cfg.train, cfg.grid).apply(s, theta, False, 1.0) for s in samples]


@pytest.fixture(scope="module")
def v2() -> Config:
    return load_config(ROOT / "config" / "compact_v2.yaml")


@pytest.fixture(scope="module")
def scene(v2: Config) -> list:
    return _load(v2)


def test_45_degree_rotation_keeps_recall_v2(v2: Config, scene: list) -> None:
    base = _rotated(v2, scene, 0.0)
    rot = _rotated(v2, scene, math.pi / 4)
    classes = {c for s in base for c in s.gt_classes}
    assert {"car", "bus", "truck"} <= classes and sum(len(s.gt_boxes) for s in base) > 50
    assert {s.ego for s in base} >= {"cav_0", "rsu_0"}
    r0, per0 = _recall(v2, base)
    r45, per45 = _recall(v2, rot)
    assert r0 >= 0.95 and abs(r0 - r45) <= 0.05, (r0, r45, per0, per45)
    assert per45["bus"] >= 0.95 and per45["truck"] >= 0.95


def test_old_compact_config_loses_big_vehicles(v2: Config, scene: list) -> None:
    """The same check fails on the old config: the test can tell the difference."""
    old = load_config(ROOT / "config" / "compact.yaml")
    assert (old.grid.x_range, old.grid.y_range) == (v2.grid.x_range, v2.grid.y_range)
    old = Config(**{**{f: getattr(old, f) for f in old.__dataclass_fields__},
                    "train": v2.train})            # same augmentation, old anchors/limits
    _, per = _recall(old, _rotated(old, scene, math.pi / 4))
    assert per["bus"] < 0.5, per
