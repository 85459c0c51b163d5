"""Anchors of several sizes, target assignment of every GT box, direction classifier in use."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from v2x_ahd_ros.config import AnchorConfig, GridSpec, load_config
from v2x_ahd_ros.model.anchors import make_anchors
from v2x_ahd_ros.model.detector import V2XAHD
from v2x_ahd_ros.model.head import HeadOutput
from v2x_ahd_ros.model.losses import detection_loss
from v2x_ahd_ros.model.targets import (
    anchor_direction,
    apply_anchor_direction,
    apply_direction,
    assign_targets,
    decode_boxes,
    direction_bin,
    force_match,
)

ROOT = Path(__file__).resolve().parents[1]
V2 = load_config(ROOT / "config" / "compact_v2.yaml")
GRID = GridSpec(x_range=(-25.6, 25.6), y_range=(-12.8, 12.8), voxel=(0.8, 0.8))


def _covered(anchors: torch.Tensor, gt: torch.Tensor, cfg: AnchorConfig) -> np.ndarray:
    """(K,) bool: GT boxes that some positive anchor's regression target decodes back to."""
    t = assign_targets(anchors, [gt], cfg, math.pi / 4)
    pos = t.labels[0] == 1
    dec = decode_boxes(t.reg[0][pos], anchors[pos]).double()
    diff = (dec[:, None, :6] - gt[None, :, :6].double()).abs().amax(-1)          # (P, K)
    yaw = torch.remainder(dec[:, None, 6] - gt[None, :, 6].double() + math.pi, 2 * math.pi)
    same = (diff < 1e-3) & ((yaw - math.pi).abs() < 1e-3)
    return same.any(0).numpy()


def test_default_anchors_keep_the_old_layout() -> None:
    cfg = AnchorConfig()
    a = make_anchors(GRID, 2, cfg)
    assert cfg.num_anchors == 2 and a.shape == (16, 32, 2, 7)
    assert torch.allclose(a[3, 5, 1], torch.tensor([-25.6 + 5.5 * 1.6, -12.8 + 3.5 * 1.6, -1.0,
                                                    3.9, 1.6, 1.56, math.pi / 2]))


def test_v2_anchors_are_sizes_times_rotations_size_major() -> None:
    a = make_anchors(V2.grid, V2.student.neck_stride, V2.anchors)
    h, w = V2.feature_hw
    assert a.shape == (h, w, 8, 7)
    cell = a[10, 20]
    assert torch.allclose(cell[:4, 3:6], torch.tensor([4.4, 1.85, 1.7]).expand(4, 3))
    assert torch.allclose(cell[4:, 3:6], torch.tensor([9.5, 2.5, 3.3]).expand(4, 3))
    assert torch.allclose(cell[:, 6], torch.tensor(V2.anchors.rotations * 2, dtype=torch.float32))
    assert torch.allclose(cell[4:, 2], torch.tensor(-0.15))
    assert V2XAHD(V2, with_teacher=False).head.cls.out_channels == 8


def test_every_gt_box_gets_a_positive_anchor_in_a_dense_scene() -> None:
    """Cars parked nose to tail, side by side, trucks, buses, every heading, near-duplicates."""
    rng = np.random.default_rng(4)
    anchors = make_anchors(V2.grid, V2.student.neck_stride, V2.anchors).view(-1, 7)
    boxes = []
    for i in range(12):        # a parking row: 5 m pitch, 2.1 m apart sideways
        boxes.append([-20 + 5.0 * i, 3.0, -1.0, 4.6, 1.9, 1.5, 0.0])
        boxes.append([-20 + 5.0 * i, 5.1, -1.0, 4.6, 1.9, 1.5, math.pi])
    for _ in range(25):
        l, w, h = [(4.4, 1.8, 1.5), (10.0, 2.5, 3.8), (13.0, 2.55, 3.3)][rng.integers(3)]
        boxes.append([rng.uniform(-45, 45), rng.uniform(-22, -5), -1.8 + h / 2, l, w, h,
                      rng.uniform(-math.pi, math.pi)])
    boxes.append([30.0, 10.0, -1.0, 4.0, 1.8, 1.5, 0.3])
    boxes.append([30.05, 10.02, -1.0, 4.0, 1.8, 1.5, 0.3])       # a near-duplicate
    gt = torch.tensor(boxes, dtype=torch.float32)
    assert _covered(anchors, gt, V2.anchors).all()


def test_gt_whose_best_anchor_is_taken_still_gets_one() -> None:
    """One rotation: the small box's best anchor is the exact match of the big box (IoU 1).

    Threshold-first assignment gave that anchor to the big box and the small one nothing."""
    cfg = AnchorConfig(rotations=(0.0,))
    anchors = make_anchors(GRID, 2, cfg).view(-1, 7)
    a = anchors[300].clone()
    big = a.clone()                                    # IoU 1 with anchor 300
    small = a.clone()
    small[3:5] = torch.tensor([1.0, 0.8])              # inside anchor 300's footprint
    small[0] += 0.2
    gt = torch.stack([big, small])
    assert _covered(anchors, gt, cfg).all()
    iou = torch.tensor([[1.0, 0.5], [0.0, 0.4], [0.0, 0.0]])
    assert force_match(iou).tolist() == [0, 1, -1]     # the loser takes its next best anchor


def test_direction_bins_resolve_the_half_turn_at_every_heading() -> None:
    # 5-degree steps, kept 0.01 rad off the bin edges (there a rounding error of the regressed
    # yaw picks the other half turn, as in every direction-bin decoder)
    yaw = torch.linspace(-math.pi, math.pi, 73)[:-1] + 0.01
    for anchor_rot in V2.anchors.rotations:
        residual = yaw - anchor_rot
        bins = direction_bin(yaw, V2.head.dir_offset)
        # the sine loss cannot tell yaw from yaw + pi: both must decode to the true heading
        for r in (residual, residual + math.pi):
            out = apply_direction(r + anchor_rot, bins, V2.head.dir_offset)
            err = torch.remainder(out - yaw + math.pi, 2 * math.pi) - math.pi
            assert err.abs().max() < 1e-4


def test_direction_classifier_is_trained_and_applied_at_decode() -> None:
    torch.manual_seed(0)
    cfg = dataclasses.replace(V2, grid=GridSpec(x_range=(-12.8, 12.8), y_range=(-6.4, 6.4),
                                                z_range=(-3.0, 3.0), voxel=(0.4, 0.4)))
    model = V2XAHD(cfg, with_teacher=False)
    h, w = cfg.feature_hw
    feat = torch.randn(1, model.fusion.out_channels, h, w)
    out = model.head(feat)
    gt = torch.tensor([[2.0, 1.0, -1.0, 4.4, 1.8, 1.5, -1.5]])    # yaw outside [pi/4, 5pi/4)
    targets = model.targets([gt])
    assert int(targets.dir[0][targets.labels[0] == 1].min()) == 1
    loss = detection_loss(out, targets, cfg.loss)
    assert float(loss["dir"].detach()) > 0
    loss["det"].backward()
    assert model.head.dir.weight.grad is not None and model.head.dir.weight.grad.abs().sum() > 0
    # decode: swapping the two direction logits turns every box by exactly pi
    with torch.no_grad():
        b1, _ = model.decode(out)
        swapped = out.dir.view(1, -1, 2, h, w).flip(2).view_as(out.dir)
        flipped = HeadOutput(out.cls, out.reg, swapped)
        b2, _ = model.decode(flipped)
    d = torch.remainder(b2[..., 6] - b1[..., 6], 2 * math.pi)
    assert torch.allclose(d, torch.full_like(d, math.pi), atol=1e-4)


@pytest.mark.parametrize("bad", [[(9.0, 2.5, 3.0)], [(9.0, -2.5, 3.0, 0.0)]])
def test_bad_extra_anchor_sizes_are_refused(bad: list) -> None:
    from v2x_ahd_ros.config import ConfigError, config_from_dict

    with pytest.raises(ConfigError, match="anchors.extra_sizes"):
        config_from_dict({"anchors": {"extra_sizes": bad}})


def test_v2_config_round_trips_through_a_checkpoint(tmp_path: Path) -> None:
    from v2x_ahd_ros.config import config_from_dict
    from v2x_ahd_ros.model.checkpoint import load_checkpoint, save_checkpoint

    assert config_from_dict(V2.to_dict()) == V2
    model = V2XAHD(V2, with_teacher=False)
    save_checkpoint(tmp_path / "v2.pt", model, V2)
    loaded, cfg, _ = load_checkpoint(tmp_path / "v2.pt")
    assert cfg.anchors.sizes == V2.anchors.sizes and cfg.anchors.num_anchors == 8
    assert loaded.head.reg.out_channels == 8 * 7
    # an old stored config (no new keys) builds the old model: one size, two rotations
    old = load_config(ROOT / "config" / "compact.yaml").to_dict()
    for section, key in (("anchors", "extra_sizes"), ("head", "ego_footprint_lw"),
                         ("data", "keep_ego_box"), ("train", "augment_full_scene"),
                         ("train", "val_protocol")):
        old[section].pop(key)
    cfg_old = config_from_dict(old)
    assert cfg_old.anchors.num_anchors == 2 and not cfg_old.head.ego_footprint_on
    assert cfg_old.data.keep_ego_box and not cfg_old.train.augment_full_scene
    assert cfg_old.data.ego_agents == "vehicles" and cfg_old.train.val_protocol == "opencood"


def _positive_rotations(cfg: AnchorConfig, box: list[float]) -> set[int]:
    anchors = make_anchors(V2.grid, V2.student.neck_stride, cfg).view(-1, 7)
    t = assign_targets(anchors, [torch.tensor([box])], cfg, math.pi / 4)
    pos = anchors[t.labels[0] == 1]
    small = pos[:, 3] < 6.0                                     # the car/van size only
    return {round(math.degrees(float(r))) for r in pos[small, 6]}


def test_rotated_matching_tells_45_from_135_degrees() -> None:
    """Enclosing boxes of the 45- and 135-degree anchors are the same square: a car at 45
    degrees is positive on both. Rotated IoU keeps it on its own orientation."""
    rotated = dataclasses.replace(V2.anchors, matching="rotated")
    for yaw, own in ((45.0, 45), (135.0, 135), (225.0, 45), (0.0, 0), (92.0, 90)):
        car = [10.4, 4.4, -0.95, 4.4, 1.85, 1.7, math.radians(yaw)]
        assert _positive_rotations(rotated, car) == {own}, yaw
    car45 = [10.4, 4.4, -0.95, 4.4, 1.85, 1.7, math.radians(45.0)]
    assert _positive_rotations(V2.anchors, car45) == {45, 135}      # the old matching


def test_rotated_matching_keeps_every_gt_covered_in_a_dense_scene() -> None:
    rng = np.random.default_rng(7)
    cfg = dataclasses.replace(V2.anchors, matching="rotated")
    anchors = make_anchors(V2.grid, V2.student.neck_stride, cfg).view(-1, 7)
    boxes = [[rng.uniform(-45, 45), rng.uniform(-22, 22), -1.0, l, w, 1.6,
              rng.uniform(-math.pi, math.pi)]
             for l, w in [(4.4, 1.8), (10.0, 2.5), (13.0, 2.55), (3.6, 1.6)] * 8]
    assert _covered(anchors, torch.tensor(boxes, dtype=torch.float32), cfg).all()


def test_unknown_matching_is_refused() -> None:
    with pytest.raises(ValueError, match="matching"):
        AnchorConfig(matching="nearest")


def test_anchor_relative_direction_resolves_the_half_turn_near_its_anchor() -> None:
    """dir_target "anchor": the label says along / against the anchor; anywhere short of 90
    degrees off the anchor's axis (so every match) it decodes back to the true heading, and a
    vehicle at 45 degrees on the 45-degree anchor has no bin edge next to it ("global" has)."""
    yaw = torch.linspace(-math.pi, math.pi, 73)[:-1]
    for anchor_rot in V2.anchors.rotations:
        a = torch.full_like(yaw, anchor_rot)
        near = torch.cos(2 * (yaw - a)) > math.cos(math.radians(170))   # < 85 deg off axis
        labels = anchor_direction(yaw, a)
        for r in (yaw - a, yaw - a + math.pi):                # the sine loss's two solutions
            out = apply_anchor_direction(r + a, labels, a)
            err = torch.remainder(out - yaw + math.pi, 2 * math.pi) - math.pi
            assert err[near].abs().max() < 1e-4
    diag = torch.tensor([math.radians(44.0), math.radians(46.0)])
    a45 = torch.full_like(diag, math.pi / 4)
    assert anchor_direction(diag, a45).tolist() == [0, 0]
    assert direction_bin(diag, V2.head.dir_offset).tolist() == [1, 0]


def test_anchor_relative_direction_targets_and_decoding() -> None:
    torch.manual_seed(0)
    cfg = dataclasses.replace(V2, grid=GridSpec(x_range=(-12.8, 12.8), y_range=(-6.4, 6.4),
                                                z_range=(-3.0, 3.0), voxel=(0.4, 0.4)),
                              head=dataclasses.replace(V2.head, dir_target="anchor"))
    model = V2XAHD(cfg, with_teacher=False)
    gt = torch.tensor([[2.0, 1.0, -1.0, 4.4, 1.8, 1.5, math.pi - 0.1]])   # against anchor 0
    t = model.targets([gt])
    pos = t.labels[0] == 1
    rot = model.anchors.reshape(-1, 7)[pos, 6]
    assert t.dir[0][pos][rot.abs() < 1e-6].tolist() and \
        set(t.dir[0][pos][rot.abs() < 1e-6].tolist()) == {1}
    h, w = cfg.feature_hw
    out = model.head(torch.randn(1, model.fusion.out_channels, h, w))
    with torch.no_grad():
        b1, _ = model.decode(out)
        swapped = out.dir.view(1, -1, 2, h, w).flip(2).view_as(out.dir)
        b2, _ = model.decode(HeadOutput(out.cls, out.reg, swapped))
    d = torch.remainder(b2[..., 6] - b1[..., 6], 2 * math.pi)
    assert torch.allclose(d, torch.full_like(d, math.pi), atol=1e-4)
    with pytest.raises(ValueError, match="dir_target"):
        dataclasses.replace(V2.head, dir_target="front")
