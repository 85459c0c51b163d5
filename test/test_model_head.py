"""Anchors, target assignment, box coding, direction bins, detection losses."""

from __future__ import annotations

import math

import pytest
import torch

from v2x_ahd_ros.config import AnchorConfig, GridSpec, HeadConfig, LossConfig
from v2x_ahd_ros.model.anchors import make_anchors
from v2x_ahd_ros.model.head import AnchorHead, HeadOutput
from v2x_ahd_ros.model.losses import detection_loss, sigmoid_focal_loss
from v2x_ahd_ros.model.targets import (
    aligned_iou,
    apply_direction,
    assign_targets,
    bev_enclosing,
    decode_boxes,
    direction_bin,
    encode_boxes,
)

GRID = GridSpec(x_range=(-12.8, 12.8), y_range=(-6.4, 6.4), voxel=(0.4, 0.4))
STRIDE = 2
ACFG = AnchorConfig()


def test_anchor_layout():
    a = make_anchors(GRID, STRIDE, ACFG)
    h, w = GRID.feature_shape(STRIDE)
    assert a.shape == (h, w, 2, 7)
    assert a[0, 0, 0, :2].tolist() == pytest.approx([-12.8 + 0.4, -6.4 + 0.4])   # cell centre
    assert a[2, 5, 1, 0].item() == pytest.approx(-12.8 + 5.5 * 0.8)            # col = x
    assert a[2, 5, 1, 1].item() == pytest.approx(-6.4 + 2.5 * 0.8)             # row = y
    assert a[..., 6].unique().tolist() == pytest.approx([0.0, math.pi / 2])
    assert a[0, 0, 0, 3:6].tolist() == pytest.approx(list(ACFG.size_lwh))


def test_encode_decode_round_trip():
    torch.manual_seed(0)
    anchors = make_anchors(GRID, STRIDE, ACFG).view(-1, 7)[:50]
    gt = anchors.clone()
    gt[:, :3] += torch.randn(50, 3)
    gt[:, 3:6] *= torch.rand(50, 3) + 0.5
    gt[:, 6] = torch.rand(50) * 6 - 3
    res = encode_boxes(gt, anchors)
    assert torch.allclose(decode_boxes(res, anchors), gt, atol=1e-5)
    d = math.hypot(ACFG.size_lwh[0], ACFG.size_lwh[1])
    assert res[0, 0].item() == pytest.approx((gt[0, 0] - anchors[0, 0]).item() / d, rel=1e-5)


def test_aligned_iou_and_enclosing():
    box = torch.tensor([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, math.pi / 2]])
    assert bev_enclosing(box)[0].tolist() == pytest.approx([-1.0, -2.0, 1.0, 2.0], abs=1e-6)
    a = torch.tensor([[0.0, 0.0, 2.0, 2.0], [5.0, 5.0, 6.0, 6.0]])
    b = torch.tensor([[1.0, 0.0, 3.0, 2.0]])
    assert aligned_iou(a, b)[:, 0].tolist() == pytest.approx([1 / 3, 0.0])


def test_assignment_positive_negative_ignored_and_forced():
    anchors = make_anchors(GRID, STRIDE, ACFG).view(-1, 7)
    on_anchor = anchors[700].clone()                                  # exact match -> positive
    on_anchor[3:6] = torch.tensor(ACFG.size_lwh)
    small = torch.tensor([3.3, -2.9, -1.0, 1.0, 0.5, 1.5, 0.3])        # low IoU -> forced best
    t = assign_targets(anchors, [torch.stack([on_anchor, small])], ACFG, HeadConfig().dir_offset)
    lab = t.labels[0]
    assert lab[700] == 1
    iou = aligned_iou(bev_enclosing(anchors), bev_enclosing(small[None]))[:, 0]
    assert iou.max() < ACFG.pos_iou and lab[int(iou.argmax())] == 1
    assert (lab == 0).sum() > 0.9 * anchors.shape[0]                  # nearly all negatives
    far = (anchors[:, 0] - on_anchor[0]).abs() > 6
    assert bool((lab[far & (iou == 0)] == 0).all())
    assert int(t.num_pos[0]) == int((lab == 1).sum())
    assert torch.allclose(t.reg[0, 700], torch.zeros(7), atol=1e-6)
    # No GT: everything negative, no positives.
    t0 = assign_targets(anchors, [torch.zeros(0, 7)], ACFG, 0.78)
    assert bool((t0.labels == 0).all()) and int(t0.num_pos[0]) == 0


def test_direction_bins_resolve_the_half_turn():
    off = HeadConfig().dir_offset
    yaw = torch.linspace(-math.pi + 0.01, math.pi - 0.01, 73)
    bins = direction_bin(yaw, off)
    # The sine loss only pins the regressed yaw modulo pi: try both representatives.
    for shift in (0.0, math.pi, -math.pi):
        rec = apply_direction(yaw + shift, bins, off)
        diff = torch.atan2(torch.sin(rec - yaw), torch.cos(rec - yaw))
        assert float(diff.abs().max()) < 1e-4


def test_losses_reward_correct_predictions():
    cfg = LossConfig()
    anchors = make_anchors(GRID, STRIDE, ACFG).view(-1, 7)
    gt = anchors[[300, 900]].clone()
    gt[:, 0] += 0.2
    gt[:, 6] += 0.1
    t = assign_targets(anchors, [gt], ACFG, HeadConfig().dir_offset)
    h, w = GRID.feature_shape(STRIDE)

    def head_out(cls_flat, reg_flat, dir_flat):
        return HeadOutput(cls_flat.view(1, h, w, 2).permute(0, 3, 1, 2),
                          reg_flat.view(1, h, w, 14).permute(0, 3, 1, 2),
                          dir_flat.view(1, h, w, 4).permute(0, 3, 1, 2))

    pos = (t.labels[0] == 1).float()
    one_hot = torch.nn.functional.one_hot
    good = head_out((pos * 16 - 8), t.reg[0].clone(), one_hot(t.dir[0], 2).float() * 10)
    bad = head_out(-(pos * 16 - 8), -t.reg[0], one_hot(1 - t.dir[0], 2).float() * 10)
    lg, lb = detection_loss(good, t, cfg), detection_loss(bad, t, cfg)
    for k in ("cls", "reg", "dir", "det"):
        assert lg[k] < lb[k], k
    assert lg["reg"] < 1e-6 and lg["cls"] < 1e-3
    # Yaw off by exactly pi costs nothing in the sine-difference regression (the bins decide).
    flipped = t.reg[0].clone()
    flipped[:, 6] += math.pi
    out = head_out(pos * 16 - 8, flipped, torch.zeros(h * w * 4))
    assert detection_loss(out, t, cfg)["reg"] < 1e-6


def test_focal_loss_values():
    x = torch.tensor([2.0, -2.0])
    y = torch.tensor([1.0, 0.0])
    fl = sigmoid_focal_loss(x, y, 0.25, 2.0)
    p = torch.sigmoid(torch.tensor(2.0))
    assert fl[0].item() == pytest.approx((0.25 * (1 - p) ** 2 * -torch.log(p)).item(), rel=1e-5)
    assert fl[1].item() == pytest.approx((0.75 * (1 - p) ** 2 * -torch.log(p)).item(), rel=1e-5)


def test_head_channels_and_prior():
    head = AnchorHead(8, 2, HeadConfig())
    out = head(torch.zeros(1, 8, 4, 6))
    assert out.cls.shape == (1, 2, 4, 6) and out.reg.shape == (1, 14, 4, 6)
    assert out.dir.shape == (1, 4, 4, 6)
    assert torch.sigmoid(out.cls).mean().item() == pytest.approx(0.01, rel=1e-3)
    no_dir = AnchorHead(8, 2, HeadConfig(direction_classifier=False))
    assert no_dir(torch.zeros(1, 8, 2, 2)).dir is None


@pytest.mark.parametrize("channels_last", [False, True])
def test_gemm_head_matches_the_conv_head_with_gradients(channels_last):
    # AnchorHead.forward (1x1 convs as GEMMs writing NHWC memory) against the nn.Conv2d calls:
    # same maps, same flat() view, same gradients, for an input in either memory format.
    torch.manual_seed(3)
    head = AnchorHead(12, 4, HeadConfig()).double()
    x = torch.randn(2, 12, 6, 10, dtype=torch.float64)
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    x.requires_grad_(True)
    res = []
    for fwd in (head.forward, head.forward_reference):
        x.grad = None
        head.zero_grad()
        out = fwd(x)
        flat = [t for t in out.flat() if t is not None]
        sum((t * torch.linspace(-1, 1, t.numel(), dtype=t.dtype).view(t.shape)).sum()
            for t in flat).backward()
        grads = {k: p.grad.clone() for k, p in head.named_parameters()}
        res.append(([t.detach() for t in flat], x.grad.clone(), grads))
    (fa, xa, pa), (fb, xb, pb) = res
    for a, b in zip(fa, fb, strict=True):
        assert torch.allclose(a, b, rtol=1e-12, atol=1e-12)
    assert torch.allclose(xa, xb, rtol=1e-12, atol=1e-12)
    for k in pa:
        assert torch.allclose(pa[k], pb[k], rtol=1e-12, atol=1e-12), k
