"""Element-wise max over the agents of each cell (F-Cooper's maxout fusion); no parameters."""

from __future__ import annotations

import torch
from torch import Tensor

from . import register_fusion
from .base import FusionBase


@register_fusion("max", aliases=("fcooper",))
class MaxFusion(FusionBase):
    def fuse(self, x: Tensor, mask: Tensor) -> Tensor:
        # Masked agents (absent, or outside their view) never win; the ego is always valid.
        neg = torch.finfo(x.dtype).min
        return x.masked_fill(~mask[:, :, None], neg).amax(dim=1)
