"""V2VNet: pose-aware graph message passing between the agents, a ConvGRU per node, a few rounds.

Paper: T.-H. Wang, S. Manivasagam, M. Liang, B. Yang, W. Zeng, R. Urtasun, "V2VNet:
Vehicle-to-Vehicle Communication for Joint Perception and Prediction", ECCV 2020 (Sec. 3.2).

Every agent of a sample is a graph node whose state starts as its own (decompressed) feature in
its own grid. In each of ``rounds`` rounds, every agent j sends to every other agent i its state
warped into i's grid by T_i_j = inv(T_ego_i) T_ego_j (the warp is redone each round, in each
receiver's frame: that is what makes the passing pose-aware); a 3x3 conv of
[warped h_j, h_i] is the message, messages are averaged over the senders that see each cell, and
a ConvGRU updates h_i. The ego's final state (plus its initial one, through a 1x1 conv) is the
fused map. Simplified: no variational image compression (the package's channel compressor is
the wire), no time-delay compensation, the message CNN is one conv layer, and a 1x1 conv reduces
the channels to ``hidden`` first to keep the pairwise passing cheap on a CPU.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from ...config import ConfigError
from ..warp import warp_to_ego
from . import register_fusion
from .base import FusionBase, FusionInput, agent_slots


@dataclass(frozen=True)
class V2VNetConfig:
    """``hidden`` channels of the node states (0 = in_channels), ``rounds`` of message passing."""

    hidden: int = 0
    rounds: int = 2

    def __post_init__(self) -> None:
        if self.hidden < 0:
            raise ConfigError(f"hidden: must be >= 0 (0 = in_channels), got {self.hidden}")
        if isinstance(self.rounds, bool) or self.rounds < 1:
            raise ConfigError(f"rounds: must be >= 1, got {self.rounds}")


class ConvGRU(nn.Module):
    """h' = (1 - z) h + z tanh(W [m, r h]), z, r = sigmoid(W [m, h]) (3x3 convolutions)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.gates = nn.Conv2d(2 * channels, 2 * channels, 3, padding=1)
        self.cand = nn.Conv2d(2 * channels, channels, 3, padding=1)

    def forward(self, m: Tensor, h: Tensor) -> Tensor:
        z, r = torch.sigmoid(self.gates(torch.cat([m, h], 1))).chunk(2, dim=1)
        cand = torch.tanh(self.cand(torch.cat([m, r * h], 1)))
        return (1 - z) * h + z * cand


def inverse_se3(T: Tensor) -> Tensor:
    """Inverse of rigid (N, 4, 4) transforms (R^T, -R^T t)."""
    R, t = T[:, :3, :3], T[:, :3, 3:]
    out = torch.zeros_like(T)
    out[:, :3, :3] = R.transpose(1, 2)
    out[:, :3, 3:] = -R.transpose(1, 2) @ t
    out[:, 3, 3] = 1.0
    return out


def sample_pairs(record_len: Tensor) -> tuple[Tensor, Tensor]:
    """(receiver, sender) flat indices of every ordered pair of distinct agents of one sample."""
    sample, _ = agent_slots(record_len)
    same = sample[:, None] == sample[None, :]
    same.fill_diagonal_(False)
    recv, send = same.nonzero(as_tuple=True)
    return recv, send


@register_fusion("v2vnet", config=V2VNetConfig)
class V2VNetFusion(FusionBase):
    permutation_invariant = True     # messages are averaged: the senders' order does not matter

    def __init__(self, in_channels: int, cfg: V2VNetConfig) -> None:
        super().__init__(in_channels, cfg)
        hidden = cfg.hidden or in_channels
        self.reduce = nn.Conv2d(in_channels, hidden, 1)
        self.message = nn.Sequential(nn.Conv2d(2 * hidden, hidden, 3, padding=1), nn.ReLU())
        self.gru = ConvGRU(hidden)
        self.out = nn.Conv2d(2 * hidden, hidden, 1)
        self.out_channels = hidden

    def forward(self, inp: FusionInput) -> Tensor:
        inp.check()
        rl = inp.record_len
        h0 = self.reduce(inp.features)                          # (sum A, hidden, H, W)
        h = h0
        recv, send = sample_pairs(rl)
        if recv.numel():
            T = inp.T_ego_agent
            T_recv_send = inverse_se3(T[recv]) @ T[send]        # sender grid -> receiver grid
        for _ in range(self.cfg.rounds):
            if recv.numel() == 0:                               # ego-only batch: no messages
                # (the message weights still join the graph, with zero gradient, so that DDP
                # sees every parameter used in every step)
                m = torch.zeros_like(h) + 0.0 * sum(p.sum() for p in self.message.parameters())
            else:
                warped, inside = warp_to_ego(h[send], T_recv_send, inp.grid)
                inside = inside.to(h.dtype)
                msg = self.message(torch.cat([warped, h[recv]], 1)) * inside
                total = torch.zeros_like(h).index_add_(0, recv, msg)
                seen = torch.zeros_like(h[:, :1]).index_add_(0, recv, inside)
                m = total / seen.clamp(min=1.0)
            h = self.gru(m, h)
        ego = torch.cumsum(rl, 0) - rl
        return self.out(torch.cat([h[ego], h0[ego]], 1))
