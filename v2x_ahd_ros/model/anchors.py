"""Anchors on the feature grid: ``len(rotations)`` boxes per cell (0 and 90 deg by default).

Layout everywhere (head channels, targets, decoding): (H, W, A, 7) flattened row-major to
(H * W * A, 7), boxes (x, y, z, l, w, h, yaw). Anchor centres are feature-cell centres.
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
    a = rot.numel()
    yy, xx, rr = torch.meshgrid(ys, xs, rot, indexing="ij")           # (H, W, A)
    l, w_, h_ = cfg.size_lwh
    out = torch.stack([
        xx, yy, torch.full_like(xx, cfg.z_center),
        torch.full_like(xx, l), torch.full_like(xx, w_), torch.full_like(xx, h_), rr,
    ], dim=-1)
    assert out.shape == (h, w, a, 7)
    return out.to(device=device, dtype=torch.float32)
