"""Warp BEV feature maps from each agent's grid into the ego grid by the relative SE(2) pose.

Every agent uses the same GridSpec in its own (height-normalized) sensor frame, so a feature map
of an agent is resampled at the positions where the ego's cell centres fall in that agent's
frame. Only the planar part of ``T_ego_agent`` matters here: yaw about z and the x/y translation
(height differences are absorbed by the height normalization of the point clouds).

Normalization (``align_corners=False``): grid_sample's -1 and +1 are the outer *edges* of the
first and last cells, so normalized u = 2 (x - x_min) / (x_max - x_min) - 1 for x and the same
with the y extent for y; cell centres then sit at -1 + (2i + 1) / W, exactly where the BEV grid
puts them. The two axes scale differently on a non-square grid, which is why the rotation
block of theta is D^-1 R^T D and not R^T.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from ..config import GridSpec


def planar_pose(T_ego_agent: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """(cos yaw, sin yaw, tx, ty) of (N, 4, 4) transforms (yaw from the rotated x axis)."""
    if T_ego_agent.dim() != 3 or T_ego_agent.shape[-2:] != (4, 4):
        raise ValueError(f"T_ego_agent: expected (N, 4, 4), got {tuple(T_ego_agent.shape)}")
    T = T_ego_agent.double()
    yaw = torch.atan2(T[:, 1, 0], T[:, 0, 0])
    return torch.cos(yaw), torch.sin(yaw), T[:, 0, 3], T[:, 1, 3]


def affine_theta(T_ego_agent: Tensor, grid: GridSpec) -> Tensor:
    """(N, 2, 3) theta for ``F.affine_grid``: ego-grid normalized coords -> agent-grid ones.

    With p = D n + c (D = half extents, c = grid centre) and q = R^T (p - t):
    m = D^-1 R^T D n + D^-1 (R^T (c - t) - c).
    """
    cos, sin, tx, ty = planar_pose(T_ego_agent)
    hx = (grid.x_range[1] - grid.x_range[0]) / 2.0
    hy = (grid.y_range[1] - grid.y_range[0]) / 2.0
    cx = (grid.x_range[1] + grid.x_range[0]) / 2.0
    cy = (grid.y_range[1] + grid.y_range[0]) / 2.0
    theta = torch.zeros(T_ego_agent.shape[0], 2, 3, dtype=torch.float64, device=T_ego_agent.device)
    # R^T = [[cos, sin], [-sin, cos]]
    theta[:, 0, 0] = cos
    theta[:, 0, 1] = sin * hy / hx
    theta[:, 1, 0] = -sin * hx / hy
    theta[:, 1, 1] = cos
    dx, dy = cx - tx, cy - ty
    theta[:, 0, 2] = (cos * dx + sin * dy - cx) / hx
    theta[:, 1, 2] = (-sin * dx + cos * dy - cy) / hy
    return theta


def is_identity(T_ego_agent: Tensor, tol: float = 1e-6) -> Tensor:
    """(N,) bool: the planar pose is the identity (the ego itself; no resampling needed)."""
    cos, sin, tx, ty = planar_pose(T_ego_agent)
    return ((cos - 1).abs() < tol) & (sin.abs() < tol) & (tx.abs() < tol) & (ty.abs() < tol)


def warp_to_ego(features: Tensor, T_ego_agent: Tensor, grid: GridSpec) -> tuple[Tensor, Tensor]:
    """Resample (N, C, H, W) agent-grid features into the ego grid.

    Returns the warped features (zeros outside the agent's grid) and a (N, 1, H, W) bool mask of
    ego cells whose centre falls inside the agent's grid. The map may be at any stride: the
    normalization depends only on the metric extent, which every stride shares.
    """
    if features.dim() != 4 or features.shape[0] != T_ego_agent.shape[0]:
        raise ValueError(
            f"warp_to_ego: features {tuple(features.shape)} and T_ego_agent "
            f"{tuple(T_ego_agent.shape)} must agree on the agent count"
        )
    n, _, h, w = features.shape
    theta = affine_theta(T_ego_agent, grid)
    # The grid comes from the poses alone (no gradient), so grid_sample's backward only needs
    # the input gradient; the CPU kernel still computes a grid gradient, which is why the
    # identity rows below skip it altogether.
    sample = F.affine_grid(theta.to(features.dtype), [n, 1, h, w], align_corners=False)
    inside = (sample.abs() <= 1.0).all(dim=-1).unsqueeze(1)
    ident = is_identity(T_ego_agent)
    moved = (~ident).nonzero()[:, 0]
    if moved.numel() == n:
        warped = _sample(features, sample)
    elif moved.numel() == 0:
        warped = features
    else:
        # The ego's own map stays bit-exact and is not resampled at all (one of every sample's
        # maps): only the other rows go through grid_sample, then land in a copy of the input.
        warped = features.index_copy(
            0, moved, _sample(features.index_select(0, moved), sample.index_select(0, moved)))
    inside = inside | ident.view(n, 1, 1, 1)
    return warped, inside


def _sample(features: Tensor, sample: Tensor) -> Tensor:
    return F.grid_sample(features, sample, mode="bilinear", padding_mode="zeros",
                         align_corners=False)


def warp_to_ego_reference(features: Tensor, T_ego_agent: Tensor,
                          grid: GridSpec) -> tuple[Tensor, Tensor]:
    """The straightforward warp (every row resampled, identity rows then put back): for tests."""
    n, _, h, w = features.shape
    sample = F.affine_grid(affine_theta(T_ego_agent, grid).to(features.dtype), [n, 1, h, w],
                           align_corners=False)
    keep = is_identity(T_ego_agent).view(n, 1, 1, 1)
    warped = torch.where(keep, features, _sample(features, sample))
    return warped, (sample.abs() <= 1.0).all(dim=-1).unsqueeze(1) | keep
