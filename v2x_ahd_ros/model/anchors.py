"""Anchors on the feature grid: every size x every rotation per cell (``cfg.num_anchors``).

Layout everywhere (head channels, targets, decoding): (H, W, A, 7) flattened row-major to
(H * W * A, 7), boxes (x, y, z, l, w, h, yaw), with A = sizes x rotations size-major (anchor
a = size a // R, rotation a % R). One size is the old layout (A = R). Anchor centres are
feature-cell centres.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..config import AnchorConfig, GridSpec


def make_anchors(grid: GridSpec, stride: int, cfg: AnchorConfig,
                 device: torch.device | str = "cpu") -> Tensor:
    """(H, W, A, 7) float32 anchors of a feature map at ``stride``."""
    h, w = grid.feature_shape(stride)
    dx, dy = grid.voxel[0] * stride, grid.voxel[1] * stride
    xs = grid.x_range[0] + (torch.arange(w, dtype=torch.float64) + 0.5) * dx
    ys = grid.y_range[0] + (torch.arange(h, dtype=torch.float64) + 0.5) * dy
    rot = torch.tensor(cfg.rotations, dtype=torch.float64)
    sizes = torch.tensor(cfg.sizes, dtype=torch.float64)               # (S, 4) l, w, h, z
    s, r = sizes.shape[0], rot.numel()
    yy, xx = torch.meshgrid(ys, xs, indexing="ij")                     # (H, W)
    per = torch.cat([sizes[:, None, [3, 0, 1, 2]].expand(s, r, 4),     # z, l, w, h
                     rot[None, :, None].expand(s, r, 1)], dim=-1).reshape(s * r, 5)
    out = torch.cat([
        torch.stack([xx, yy], dim=-1)[:, :, None, :].expand(h, w, s * r, 2),
        per[None, None].expand(h, w, s * r, 5),
    ], dim=-1)
    assert out.shape == (h, w, cfg.num_anchors, 7)
    return out.to(device=device, dtype=torch.float32).contiguous()
