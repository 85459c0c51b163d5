"""The one fusion interface every method implements, plus the warp + regroup they share.

Every method receives one typed :class:`FusionInput` (HEAL-style shapes; agents of all samples
flattened, ego first within each sample):

    features     (sum A, C, H, W)  float    decompressed BEV features, each in its agent's own grid
    record_len   (B,)              int64    agents per sample (>= 1; sample b owns a contiguous run)
    T_ego_agent  (sum A, 4, 4)     float32  agent -> ego of its sample (identity for the ego)
    agent_types  (sum A,)          int64    0 vehicle, 1 infrastructure (AgentInfo.agent_type)
    time_delay   (sum A,)          float32  s, ego stamp - agent feature stamp (0 for the ego;
                                            from the message stamps live; in training 0,
                                            or the simulated latency, train.latency_ms)
    grid, stride                            GridSpec of every agent and the feature map's stride
    returns      (B, out_channels, H, W)    the fused map of each ego (a Tensor, or a
                                            :class:`FusionOutput` carrying auxiliary losses)

A method is one file in this package that subclasses ``FusionBase`` and is registered with
``@register_fusion("name", config=TheMethodsConfig)``; the detector never names a method.
``FusionBase.warp_and_regroup`` warps every agent into its ego's grid once and pads the samples
to (B, L, C, H, W) with a (B, L, H, W) mask that is False for absent (padding) agents and for ego
cells outside an agent's warped view. Real agent types and delays travel with the features, so a
method that reads them (V2X-ViT) never sees zero-filled stand-ins for information that exists.

Optional agent-side hook: a method may define ``agent_select(feature (n, C, H, W)) ->
(n, 1, H, W) bool map of the cells the agent shares``; the staged model runs it on the agent
side after ``compress`` (live and in training) and zeroes the unshared wire cells of what the
others receive; an agent's own map (the ego's, in its own fusion) keeps every cell.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from ...config import GridSpec
from ..warp import warp_to_ego


@dataclass(frozen=True)
class FusionInput:
    """What every fusion method receives (shapes in the module docstring)."""

    features: Tensor
    record_len: Tensor
    T_ego_agent: Tensor
    agent_types: Tensor
    time_delay: Tensor
    grid: GridSpec
    stride: int

    @classmethod
    def build(cls, features: Tensor, record_len: Tensor, T_ego_agent: Tensor, grid: GridSpec,
              stride: int, agent_types: Tensor | None = None,
              time_delay: Tensor | None = None) -> FusionInput:
        """Move everything to the features' device and dtypes; missing agent types mean
        "vehicle" and missing delays 0 s (training without simulated latency)."""
        dev = features.device
        n = int(features.shape[0])
        types = (torch.zeros(n, dtype=torch.long, device=dev) if agent_types is None
                 else agent_types.to(dev, torch.long).reshape(-1))
        delay = (torch.zeros(n, dtype=torch.float32, device=dev) if time_delay is None
                 else time_delay.to(dev, torch.float32).reshape(-1))
        return cls(features, record_len.to(dev, torch.long), T_ego_agent.to(dev, torch.float32),
                   types, delay, grid, int(stride))

    @property
    def batch_size(self) -> int:
        return int(self.record_len.numel())

    @property
    def total_agents(self) -> int:
        return int(self.features.shape[0])

    def replace(self, **changes: Any) -> FusionInput:
        return dataclasses.replace(self, **changes)

    def check(self) -> None:
        """Raise ValueError naming the disagreeing field (cheap; runs on every call)."""
        f, rl = self.features, self.record_len
        if f.dim() != 4:
            raise ValueError(f"fusion: features must be (sum A, C, H, W), got {tuple(f.shape)}")
        if rl.dim() != 1 or rl.numel() == 0:
            raise ValueError(f"fusion: record_len must be (B,), got {tuple(rl.shape)}")
        if int(rl.min()) < 1:
            raise ValueError(
                f"fusion: every sample needs at least its ego, record_len={rl.tolist()}")
        total = int(rl.sum())
        if total != f.shape[0] or self.T_ego_agent.shape != (total, 4, 4):
            raise ValueError(
                f"fusion: record_len sums to {total} agents but features has {f.shape[0]} "
                f"and T_ego_agent has shape {tuple(self.T_ego_agent.shape)}")
        for name in ("agent_types", "time_delay"):
            shape = tuple(getattr(self, name).shape)
            if shape != (total,):
                raise ValueError(f"fusion: {name} must be ({total},), got {shape}")
        hw = self.grid.feature_shape(self.stride)
        if tuple(f.shape[-2:]) != hw:
            raise ValueError(
                f"fusion: features are {tuple(f.shape[-2:])}, grid/stride {self.stride} gives {hw}")


@dataclass(frozen=True)
class FusionOutput:
    """A fused map plus named auxiliary losses (weighted 1.0 into the training loss)."""

    fused: Tensor
    aux_losses: dict[str, Tensor] = dataclasses.field(default_factory=dict)


def agent_slots(record_len: Tensor) -> tuple[Tensor, Tensor]:
    """(sample index, slot within sample) of each flattened agent; slot 0 = ego."""
    n = record_len.to(torch.long)
    sample = torch.repeat_interleave(torch.arange(n.numel(), device=n.device), n)
    start = torch.cumsum(n, 0) - n
    slot = torch.arange(sample.numel(), device=n.device) - start[sample]
    return sample, slot


def regroup(x: Tensor, record_len: Tensor) -> tuple[Tensor, Tensor]:
    """(sum A, ...) -> padded (B, L, ...) with L = max agents, and a (B, L) presence mask.

    When every sample has L agents there is no padding and the result is a view of ``x``."""
    b, l = record_len.numel(), int(record_len.max())
    if b * l == x.shape[0]:         # sum = B * max: every sample has L agents
        return x.view((b, l) + tuple(x.shape[1:])), torch.ones(b, l, dtype=torch.bool,
                                                               device=x.device)
    sample, slot = agent_slots(record_len)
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
    """Base class: ``in_channels`` -> ``out_channels``; ``cfg`` is the method's own frozen config
    dataclass (the one it was registered with). Subclasses implement ``fuse`` or ``forward``."""

    def __init__(self, in_channels: int, cfg: Any) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = in_channels
        self.cfg = cfg

    def warp_and_regroup(self, inp: FusionInput) -> tuple[Tensor, Tensor]:
        """Warped, padded (B, L, C, H, W) and the (B, L, H, W) bool validity mask."""
        inp.check()
        warped, inside = warp_to_ego(inp.features, inp.T_ego_agent, inp.grid)
        padded, present = regroup(warped, inp.record_len)
        mask, _ = regroup(inside[:, 0], inp.record_len)
        return padded, mask & present[:, :, None, None]

    def fuse(self, x: Tensor, mask: Tensor) -> Tensor:  # pragma: no cover - abstract
        """(B, L, C, H, W), (B, L, H, W) -> (B, out_channels, H, W); slot 0 is the ego."""
        raise NotImplementedError

    def forward(self, inp: FusionInput) -> Tensor | FusionOutput:
        return self.fuse(*self.warp_and_regroup(inp))


def fused_map(out: Tensor | FusionOutput) -> tuple[Tensor, dict[str, Tensor]]:
    """(fused map, auxiliary losses) of whatever a fusion module's forward returned."""
    if isinstance(out, FusionOutput):
        return out.fused, dict(out.aux_losses)
    return out, {}
