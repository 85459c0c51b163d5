"""OPV2V attentive fusion: per-cell single-head self-attention across the agents.

Paper: R. Xu, H. Xiang, X. Xia, X. Han, J. Li, J. Ma, "OPV2V: An Open Benchmark Dataset and
Fusion Pipeline for Perception with Vehicle-to-Vehicle Communication", ICRA 2022 (Sec. IV-B,
"attentive fusion").

Per BEV cell the warped features of the agents are the tokens; queries, keys and values are the
features themselves (no projections, as in the paper's self-attention), scaled by 1/sqrt(C), and
the fused cell is the ego's output token. Simplified: the paper fuses at every scale of its
backbone; here fusion happens once, on the neck's map (the slot every method of this package
shares), and only the ego's query is computed (the other agents' outputs are never read).
Parameter-free; absent agents and out-of-view cells are masked out of the keys.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from torch import Tensor

from ...config import ConfigError
from . import register_fusion
from .base import FusionBase


@dataclass(frozen=True)
class AttConfig:
    """``temperature`` 0 = sqrt(C) (scaled dot-product attention); > 0 divides the scores."""

    temperature: float = 0.0

    def __post_init__(self) -> None:
        if self.temperature < 0:
            raise ConfigError(f"temperature: must be >= 0 (0 = sqrt(C)), got {self.temperature}")


@register_fusion("att", config=AttConfig)
class AttFusion(FusionBase):
    # Claim checked by the contract test: reordering the non-ego agents leaves the output as is.
    permutation_invariant = True

    def fuse(self, x: Tensor, mask: Tensor) -> Tensor:
        b, l, c, h, w = x.shape
        scale = self.cfg.temperature or math.sqrt(c)
        # Scores of the ego query against every agent's key, per cell: (B, L, H, W).
        scores = (x * x[:, :1]).sum(2) / scale
        scores = scores.masked_fill(~mask, float("-inf"))   # the ego key is always valid
        attn = scores.softmax(dim=1)
        return (attn[:, :, None] * x).sum(1)
