"""Anchor target assignment and the residual box coding of the peers (OpenCOOD / SECOND).

Coding, anchor a = (xa, ya, za, la, wa, ha, ra), d = sqrt(la^2 + wa^2):
    (xg - xa) / d, (yg - ya) / d, (zg - za) / ha, log(lg / la), log(wg / wa), log(hg / ha), rg - ra
Assignment: IoU of axis-aligned BEV boxes (each box replaced by the axis-aligned rectangle that
encloses its rotated footprint; ``AnchorConfig.matching="rotated"``: the exact IoU of the rotated
footprints, which tells a 45-degree anchor from a 135-degree one); positive if IoU > pos_iou or
if the anchor is forced to a GT as its best free anchor (every GT box gets one, see
``force_match``), negative if IoU < neg_iou, otherwise ignored. Direction bins resolve the
180 deg ambiguity left by the sine-difference yaw loss.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from ..config import AnchorConfig
from .iou import pairwise_iou


@dataclass
class Targets:
    """Per-anchor targets of a batch (anchors flattened as (H * W * A))."""

    labels: Tensor      # (B, M) int64: 1 positive, 0 negative, -1 ignored
    reg: Tensor         # (B, M, 7) float: encoded residuals (valid where labels == 1)
    dir: Tensor         # (B, M) int64: direction bin of the matched GT (valid where labels == 1)
    num_pos: Tensor     # (B,) int64


def limit_period(angle: Tensor, offset: float = 0.5, period: float = math.pi) -> Tensor:
    """angle - floor(angle / period + offset) * period: into [-offset*period, (1-offset)*period)."""
    return angle - torch.floor(angle / period + offset) * period


def bev_enclosing(boxes: Tensor) -> Tensor:
    """(N, 7) -> (N, 4) axis-aligned [x1, y1, x2, y2] enclosing each rotated BEV footprint."""
    c, s = torch.cos(boxes[:, 6]).abs(), torch.sin(boxes[:, 6]).abs()
    hx = 0.5 * (boxes[:, 3] * c + boxes[:, 4] * s)
    hy = 0.5 * (boxes[:, 3] * s + boxes[:, 4] * c)
    return torch.stack([boxes[:, 0] - hx, boxes[:, 1] - hy, boxes[:, 0] + hx, boxes[:, 1] + hy], 1)


def aligned_iou(a: Tensor, b: Tensor) -> Tensor:
    """(N, 4) x (K, 4) axis-aligned rectangles -> (N, K) IoU."""
    lt = torch.maximum(a[:, None, :2], b[None, :, :2])
    rb = torch.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = (rb - lt).clamp(min=0).prod(-1)
    area_a = (a[:, 2:] - a[:, :2]).prod(-1)
    area_b = (b[:, 2:] - b[:, :2]).prod(-1)
    return inter / (area_a[:, None] + area_b[None, :] - inter).clamp(min=1e-9)


def encode_boxes(boxes: Tensor, anchors: Tensor) -> Tensor:
    """(..., 7) GT boxes and matching anchors -> (..., 7) residuals."""
    d = torch.sqrt(anchors[..., 3] ** 2 + anchors[..., 4] ** 2)
    return torch.stack([
        (boxes[..., 0] - anchors[..., 0]) / d,
        (boxes[..., 1] - anchors[..., 1]) / d,
        (boxes[..., 2] - anchors[..., 2]) / anchors[..., 5],
        torch.log(boxes[..., 3] / anchors[..., 3]),
        torch.log(boxes[..., 4] / anchors[..., 4]),
        torch.log(boxes[..., 5] / anchors[..., 5]),
        boxes[..., 6] - anchors[..., 6],
    ], dim=-1)


def decode_boxes(residuals: Tensor, anchors: Tensor) -> Tensor:
    """Inverse of ``encode_boxes`` (yaw not yet direction-corrected)."""
    d = torch.sqrt(anchors[..., 3] ** 2 + anchors[..., 4] ** 2)
    r = residuals
    return torch.stack([
        r[..., 0] * d + anchors[..., 0],
        r[..., 1] * d + anchors[..., 1],
        r[..., 2] * anchors[..., 5] + anchors[..., 2],
        torch.exp(r[..., 3].clamp(max=6.0)) * anchors[..., 3],
        torch.exp(r[..., 4].clamp(max=6.0)) * anchors[..., 4],
        torch.exp(r[..., 5].clamp(max=6.0)) * anchors[..., 5],
        r[..., 6] + anchors[..., 6],
    ], dim=-1)


def direction_bin(yaw: Tensor, dir_offset: float) -> Tensor:
    """0 if yaw lies in [offset, offset + pi) (mod 2 pi), else 1."""
    rot = limit_period(yaw - dir_offset, 0.0, 2 * math.pi)
    return torch.floor(rot / math.pi).clamp(0, 1).long()


def anchor_direction(yaw: Tensor, anchor_yaw: Tensor) -> Tensor:
    """0 if a box of ``yaw`` faces along its anchor's heading (within 90 degrees), else 1."""
    return (torch.cos(yaw - anchor_yaw) < 0).long()


def apply_anchor_direction(yaw: Tensor, dir_label: Tensor, anchor_yaw: Tensor) -> Tensor:
    """Fold a regressed yaw to within 90 degrees of its anchor's heading, then turn it by pi
    where ``dir_label`` says the box faces against the anchor; result in [-pi, pi)."""
    rot = limit_period(yaw - anchor_yaw, 0.5, math.pi)
    out = anchor_yaw + rot + math.pi * dir_label.to(yaw.dtype)
    return limit_period(out, 0.5, 2 * math.pi)


def apply_direction(yaw: Tensor, dir_label: Tensor, dir_offset: float) -> Tensor:
    """Fold a regressed yaw into the half turn that ``dir_label`` selects; result in [-pi, pi)."""
    rot = limit_period(yaw - dir_offset, 0.0, math.pi)
    out = rot + dir_offset + math.pi * dir_label.to(yaw.dtype)
    return limit_period(out, 0.5, 2 * math.pi)


def force_match(iou: Tensor) -> Tensor:
    """(M,) GT index forced onto anchors (-1 = none) so that every GT keeps an anchor.

    Each GT takes its best anchor(s) (all ties); an anchor that is the best of several GT goes
    to the GT it overlaps most (lowest index on a tie) and the others take their next best
    anchor not yet forced, round after round (one round unless GT share a best anchor). A GT
    that overlaps no anchor at all (IoU 0 everywhere, e.g. centred off the grid) gets none.
    The forced match overrides an IoU-threshold match, so no GT loses its only anchor to a
    neighbour whose IoU with it is higher (the gap of taking the threshold match first).
    """
    m, k = iou.shape
    forced = torch.full((m,), -1, dtype=torch.long, device=iou.device)
    if k == 0 or m == 0:
        return forced
    free = torch.ones(m, dtype=torch.bool, device=iou.device)
    todo = torch.ones(k, dtype=torch.bool, device=iou.device)
    neg = iou.new_full((), -1.0)
    for _ in range(k):      # rounds, each vectorized over anchors and GT; usually one
        masked = torch.where(free[:, None] & todo[None, :], iou, neg)      # (M, K)
        best = masked.max(dim=0).values                                    # (K,)
        todo &= best > 0
        if not bool(todo.any()):
            break
        cand = (masked == best[None]) & todo[None, :]                      # (M, K) ties kept
        claimed = cand.any(dim=1)
        winner = torch.where(cand, masked, neg).argmax(dim=1)              # first max per anchor
        forced[claimed] = winner[claimed]
        free &= ~claimed
        got = torch.zeros(k, dtype=torch.bool, device=iou.device)
        got[winner[claimed]] = True
        todo &= ~got
    return forced


def assign_targets(anchors: Tensor, gt_boxes: list[Tensor], cfg: AnchorConfig,
                   dir_offset: float, dir_target: str = "global") -> Targets:
    """Targets for flattened (M, 7) anchors and one (K_b, 7) GT tensor per sample.

    ``dir_target`` (``HeadConfig.dir_target``): "global" bins from ``dir_offset``, or "anchor"
    (``anchor_direction``: along or against the matched anchor's heading).

    Every GT box that overlaps any anchor gets at least one positive anchor (``force_match``).
    """
    m = anchors.shape[0]
    rotated = cfg.matching == "rotated"
    if rotated:     # exact rotated IoU (numpy, only the pairs whose bounds overlap)
        anchors_np = anchors.detach().cpu().double().numpy()
    else:
        anchor_bev = bev_enclosing(anchors)
    labels, regs, dirs = [], [], []
    for gt in gt_boxes:  # loop over the batch only; everything per anchor is vectorized
        gt = gt.to(anchors)
        lab = torch.zeros(m, dtype=torch.long, device=anchors.device)
        reg = anchors.new_zeros(m, 7)
        dr = torch.zeros(m, dtype=torch.long, device=anchors.device)
        if gt.shape[0]:
            if rotated:
                iou = torch.from_numpy(pairwise_iou(anchors_np, gt.detach().cpu().double().numpy(),
                                                    "bev")).to(anchors)            # (M, K)
            else:
                iou = aligned_iou(anchor_bev, bev_enclosing(gt))           # (M, K)
            best_iou, best_gt = iou.max(dim=1)
            lab[(best_iou >= cfg.neg_iou) & (best_iou <= cfg.pos_iou)] = -1
            pos = best_iou > cfg.pos_iou
            forced = force_match(iou)
            has_forced = forced >= 0
            best_gt = torch.where(has_forced, forced, best_gt)
            pos = pos | has_forced
            lab[pos] = 1
            matched = gt[best_gt[pos]]
            reg[pos] = encode_boxes(matched, anchors[pos])
            dr[pos] = (anchor_direction(matched[:, 6], anchors[pos, 6]) if dir_target == "anchor"
                       else direction_bin(matched[:, 6], dir_offset))
        labels.append(lab)
        regs.append(reg)
        dirs.append(dr)
    lab_t = torch.stack(labels)
    return Targets(labels=lab_t, reg=torch.stack(regs), dir=torch.stack(dirs),
                   num_pos=(lab_t == 1).sum(dim=1))
