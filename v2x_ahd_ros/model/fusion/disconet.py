"""DiscoNet: a learned collaboration graph with a weight per agent per cell, trained with
distillation from early fusion.

Paper: Y. Li, S. Ren, P. Wu, S. Chen, C. Feng, W. Zhang, "Learning Distilled Collaboration Graph
for Multi-Agent Perception", NeurIPS 2021.

Per cell, the edge j -> ego gets a score from a small 1x1 conv network on [h_ego, warped h_j];
a softmax over the agents that see the cell (the ego always does) turns the scores into edge
weights and the fused cell is the weighted sum of the warped features. The distillation half of
the method is configured in ``config/methods/disconet.yaml``: the detector's teacher is an
early-fusion encoder on the fused cloud of each ego, and ``loss.lambda_kd`` pulls the student
towards it. Simplified: the paper distills the *fused* intermediate feature of every agent and
uses a 4-layer 3x3 edge encoder; here the KD term is the detector's own (teacher neck feature vs
the ego's uncompressed student feature, per BEV cell, temperature ``loss.kd_temperature``) and the
edge encoder is two 1x1 convolutions.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from ...config import ConfigError
from . import register_fusion
from .base import FusionBase


@dataclass(frozen=True)
class DiscoNetConfig:
    """``hidden`` channels of the edge encoder (1x1 conv [h_ego, h_j] -> hidden -> 1)."""

    hidden: int = 32

    def __post_init__(self) -> None:
        if isinstance(self.hidden, bool) or self.hidden < 1:
            raise ConfigError(f"hidden: must be >= 1, got {self.hidden}")


@register_fusion("disconet", config=DiscoNetConfig)
class DiscoNetFusion(FusionBase):
    permutation_invariant = True

    def __init__(self, in_channels: int, cfg: DiscoNetConfig) -> None:
        super().__init__(in_channels, cfg)
        self.edge = nn.Sequential(nn.Conv2d(2 * in_channels, cfg.hidden, 1), nn.ReLU(),
                                  nn.Conv2d(cfg.hidden, 1, 1))

    def edge_weights(self, x: Tensor, mask: Tensor) -> Tensor:
        """(B, L, H, W) softmax edge weights of every agent towards the ego (0 where masked)."""
        b, l, c, h, w = x.shape
        ego = x[:, :1].expand(-1, l, -1, -1, -1)
        pairs = torch.cat([ego, x], 2).reshape(b * l, 2 * c, h, w)
        scores = self.edge(pairs).view(b, l, h, w)
        return scores.masked_fill(~mask, float("-inf")).softmax(dim=1)

    def fuse(self, x: Tensor, mask: Tensor) -> Tensor:
        return (self.edge_weights(x, mask)[:, :, None] * x).sum(1)
