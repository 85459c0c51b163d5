"""Where2comm: spatial-confidence-driven sparse sharing under a bandwidth budget, and
confidence-aware attention fusion on the ego.

Paper: Y. Hu, S. Fang, Z. Lei, Y. Zhong, S. Chen, "Where2comm: Communication-Efficient
Collaborative Perception via Spatial Confidence Maps", NeurIPS 2022.

Agent side (``agent_select``, run by the staged model after ``compress``, live and in training):
a confidence generator (1x1 conv -> sigmoid) scores every BEV cell of the agent's own feature;
the agent shares the cells whose confidence exceeds ``threshold`` and, with a bandwidth budget
``top_k_ratio`` > 0, at most that fraction of its cells (the most confident ones). Unshared wire
cells are zero, so the feature message's sparse encoding (``features.ENCODING_SPARSE_COO``)
carries only the shared ones; ``sparse_message_bytes`` gives the payload size.
Ego side: per-cell attention of the ego's query over the agents' warped features, with
log-confidence (from the same generator, on the received features) added to each agent's score
and absent / out-of-view cells masked.
Simplified: the paper's confidence map is the detection head's classification map and its
fusion runs at several scales with multi-round communication; here the generator is a 1x1 conv
of its own, trained through the ego-side attention bias only (the binary selection passes no
gradient), fusion is single-scale and single-round.
As in the paper, the ego fuses its own map whole: only the collaborators' maps are selected
(the detector keeps the ego rows of a batch whole; live, an encoder also sends its whole map on
``/<agent>/feature_own``, which only its own ego's fusion node reads).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from ...config import ConfigError
from . import register_fusion
from .base import FusionBase


@dataclass(frozen=True)
class Where2commConfig:
    """``threshold``: share cells with confidence above it; ``top_k_ratio``: bandwidth budget,
    the largest fraction of an agent's cells it may share (0 = no budget, threshold only)."""

    threshold: float = 0.01
    top_k_ratio: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.threshold < 1.0:
            raise ConfigError(f"threshold: must lie in [0, 1), got {self.threshold}")
        if not 0.0 <= self.top_k_ratio <= 1.0:
            raise ConfigError(f"top_k_ratio: must lie in [0, 1] (0 = no budget), "
                              f"got {self.top_k_ratio}")


def sparse_message_bytes(shared: Tensor, channels: int, itemsize: int = 2) -> Tensor:
    """(n,) payload bytes of each agent's sparse COO message (count + u32 indices + values)."""
    k = shared.flatten(1).sum(1)
    return 4 + k * (4 + channels * itemsize)


@register_fusion("where2comm", config=Where2commConfig)
class Where2commFusion(FusionBase):
    permutation_invariant = True

    def __init__(self, in_channels: int, cfg: Where2commConfig) -> None:
        super().__init__(in_channels, cfg)
        self.confidence = nn.Conv2d(in_channels, 1, 1)
        nn.init.zeros_(self.confidence.weight)
        nn.init.constant_(self.confidence.bias, 2.0)     # starts by sharing everything (0.88)

    def confidence_map(self, feature: Tensor) -> Tensor:
        """(n, C, H, W) -> (n, 1, H, W) confidence in (0, 1)."""
        return torch.sigmoid(self.confidence(feature))

    @torch.no_grad()
    def agent_select(self, feature: Tensor) -> Tensor:
        """(n, C, H, W) own features -> (n, 1, H, W) bool map of the cells the agent shares."""
        conf = self.confidence_map(feature)
        shared = conf > self.cfg.threshold
        if self.cfg.top_k_ratio > 0:
            n, _, h, w = conf.shape
            k = max(1, math.ceil(self.cfg.top_k_ratio * h * w))
            top = conf.flatten(1).topk(k, dim=1).indices
            budget = torch.zeros(n, h * w, dtype=torch.bool, device=conf.device)
            budget.scatter_(1, top, True)
            shared = shared & budget.view(n, 1, h, w)
        return shared

    def fuse(self, x: Tensor, mask: Tensor) -> Tensor:
        b, l, c, h, w = x.shape
        conf = self.confidence_map(x.reshape(b * l, c, h, w)).view(b, l, h, w)
        scores = (x * x[:, :1]).sum(2) / math.sqrt(c) + torch.log(conf.clamp(min=1e-6))
        scores = scores.masked_fill(~mask, float("-inf"))
        return (scores.softmax(dim=1)[:, :, None] * x).sum(1)
