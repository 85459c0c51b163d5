"""Detection losses: sigmoid focal loss for classes, smooth-L1 with a sine yaw difference for
boxes, cross entropy for direction bins. Each sample is normalized by its positive count."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from ..config import LossConfig
from .head import HeadOutput
from .targets import Targets


def sigmoid_focal_loss(logits: Tensor, target: Tensor, alpha: float, gamma: float) -> Tensor:
    """Element-wise focal loss (Lin et al.) of logits against {0, 1} targets."""
    p = torch.sigmoid(logits)
    ce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    p_t = p * target + (1 - p) * (1 - target)
    alpha_t = alpha * target + (1 - alpha) * (1 - target)
    return alpha_t * (1 - p_t).pow(gamma) * ce


def smooth_l1(diff: Tensor, beta: float) -> Tensor:
    a = diff.abs()
    return torch.where(a < beta, 0.5 * a * a / beta, a - 0.5 * beta)


def sine_difference(pred: Tensor, target: Tensor) -> tuple[Tensor, Tensor]:
    """Replace the yaw channel so that pred - target = sin(pred_yaw - target_yaw)."""
    p6, t6 = pred[..., 6:7], target[..., 6:7]
    ps = torch.sin(p6) * torch.cos(t6)
    ts = torch.cos(p6) * torch.sin(t6)
    return torch.cat([pred[..., :6], ps], -1), torch.cat([target[..., :6], ts], -1)


def detection_loss(out: HeadOutput, targets: Targets, cfg: LossConfig) -> dict[str, Tensor]:
    """{'cls', 'reg', 'dir', 'det'} scalars; 'det' = weighted sum (the paper's L_det)."""
    cls, reg, dr = out.flat()
    cls, reg = cls.float(), reg.float()
    labels = targets.labels
    pos = labels == 1
    norm = targets.num_pos.clamp(min=1).to(cls.dtype)[:, None]              # (B, 1)
    b = cls.shape[0]
    cared = (labels >= 0).to(cls.dtype)
    fl = sigmoid_focal_loss(cls, pos.to(cls.dtype), cfg.focal_alpha, cfg.focal_gamma)
    loss_cls = (fl * cared / norm).sum() / b
    w_pos = pos.to(cls.dtype) / norm
    p, t = sine_difference(reg, targets.reg)
    loss_reg = (smooth_l1(p - t, cfg.smooth_l1_beta).sum(-1) * w_pos).sum() / b
    if dr is not None:
        ce = F.cross_entropy(dr.float().reshape(-1, 2), targets.dir.reshape(-1), reduction="none")
        loss_dir = (ce.view_as(w_pos) * w_pos).sum() / b
    else:
        loss_dir = cls.new_zeros(())
    det = cfg.cls_weight * loss_cls + cfg.reg_weight * loss_reg + cfg.dir_weight * loss_dir
    return {"cls": loss_cls, "reg": loss_reg, "dir": loss_dir, "det": det}
