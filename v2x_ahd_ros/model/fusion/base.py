"""The one fusion interface every method implements, plus the warp + regroup they share.

Shapes (HEAL-style; agents of all samples flattened, ego first within each sample):

    features     (sum A, C, H, W)  float  decompressed BEV features, each in its agent's own grid
    record_len   (B,)              int    agents per sample (>= 1; sample b owns a contiguous run)
    T_ego_agent  (sum A, 4, 4)     float  agent -> ego of its sample (identity for the ego)
    grid, stride                          GridSpec of every agent and the feature map's stride
    returns      (B, out_channels, H, W)  the fused map of each ego

A method is one file in this package that subclasses ``FusionBase`` (or satisfies
``FusionModule``) and is registered with ``@register_fusion("name")``; the detector never names
a method. ``FusionBase.warp_and_regroup`` warps every agent into its ego's grid once and pads the
samples to (B, L, C, H, W) with a (B, L, H, W) mask that is False for absent (padding) agents and
for ego cells outside an agent's warped view.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch
from torch import Tensor, nn

from ...config import FusionConfig, GridSpec
from ..warp import warp_to_ego


@runtime_checkable
class FusionModule(Protocol):
    """Callable fusion module: see the module docstring for the shapes."""

    out_channels: int

    def __call__(self, features: Tensor, record_len: Tensor, T_ego_agent: Tensor,
                 grid: GridSpec, stride: int) -> Tensor: ...


def check_inputs(features: Tensor, record_len: Tensor, T_ego_agent: Tensor, grid: GridSpec,
                 stride: int) -> None:
    """Raise ValueError naming the disagreeing input (cheap; runs on every call)."""
    if features.dim() != 4:
        raise ValueError(f"fusion: features must be (sum A, C, H, W), got {tuple(features.shape)}")
    if record_len.dim() != 1 or record_len.numel() == 0:
        raise ValueError(f"fusion: record_len must be (B,), got {tuple(record_len.shape)}")
    if int(record_len.min()) < 1:
        raise ValueError(
            f"fusion: every sample needs at least its ego, record_len={record_len.tolist()}")
    total = int(record_len.sum())
    if total != features.shape[0] or T_ego_agent.shape != (total, 4, 4):
        raise ValueError(
            f"fusion: record_len sums to {total} agents but features has {features.shape[0]} "
            f"and T_ego_agent has shape {tuple(T_ego_agent.shape)}"
        )
    hw = grid.feature_shape(stride)
    if tuple(features.shape[-2:]) != hw:
        raise ValueError(
            f"fusion: features are {tuple(features.shape[-2:])}, grid/stride {stride} gives {hw}")


def agent_slots(record_len: Tensor) -> tuple[Tensor, Tensor]:
    """(sample index, slot within sample) of each flattened agent; slot 0 = ego."""
    n = record_len.to(torch.long)
    sample = torch.repeat_interleave(torch.arange(n.numel(), device=n.device), n)
    start = torch.cumsum(n, 0) - n
    slot = torch.arange(sample.numel(), device=n.device) - start[sample]
    return sample, slot


def regroup(x: Tensor, record_len: Tensor) -> tuple[Tensor, Tensor]:
    """(sum A, ...) -> padded (B, L, ...) with L = max agents, and a (B, L) presence mask."""
    sample, slot = agent_slots(record_len)
    b, l = record_len.numel(), int(record_len.max())
    out = x.new_zeros((b, l) + tuple(x.shape[1:]))
    out[sample, slot] = x
    present = torch.zeros(b, l, dtype=torch.bool, device=x.device)
    present[sample, slot] = True
    return out, present


def ungroup(x: Tensor, record_len: Tensor) -> Tensor:
    """Inverse of ``regroup``: padded (B, L, ...) -> (sum A, ...)."""
    sample, slot = agent_slots(record_len)
    return x[sample, slot]


class FusionBase(nn.Module):
    """Base class: ``in_channels`` -> ``out_channels``; subclasses implement ``fuse``."""

    def __init__(self, in_channels: int, cfg: FusionConfig) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = in_channels
        self.cfg = cfg

    def warp_and_regroup(self, features: Tensor, record_len: Tensor, T_ego_agent: Tensor,
                         grid: GridSpec, stride: int) -> tuple[Tensor, Tensor]:
        """Warped, padded (B, L, C, H, W) and the (B, L, H, W) bool validity mask."""
        check_inputs(features, record_len, T_ego_agent, grid, stride)
        warped, inside = warp_to_ego(features, T_ego_agent.to(features.device), grid)
        padded, present = regroup(warped, record_len)
        mask, _ = regroup(inside[:, 0], record_len)
        return padded, mask & present[:, :, None, None]

    def fuse(self, x: Tensor, mask: Tensor) -> Tensor:  # pragma: no cover - abstract
        """(B, L, C, H, W), (B, L, H, W) -> (B, out_channels, H, W); slot 0 is the ego."""
        raise NotImplementedError

    def forward(self, features: Tensor, record_len: Tensor, T_ego_agent: Tensor,
                grid: GridSpec, stride: int) -> Tensor:
        x, mask = self.warp_and_regroup(features, record_len, T_ego_agent, grid, stride)
        return self.fuse(x, mask)
