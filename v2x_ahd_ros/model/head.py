"""Anchor head: 1x1 convolutions for class, box residuals and (optionally) direction bins.

Channel layout is anchor-major: class channel a, regression channels a*7 .. a*7+6, direction
channels a*2 .. a*2+1, matching the (H, W, A) anchor layout of ``anchors.py``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from ..config import HeadConfig
from .gemm_conv import conv1x1_nhwc


@dataclass
class HeadOutput:
    """Raw head maps of a batch."""

    cls: Tensor             # (B, A, H, W) logits
    reg: Tensor             # (B, A * 7, H, W) residuals
    dir: Tensor | None      # (B, A * 2, H, W) direction-bin logits, None without the classifier

    @property
    def batch_size(self) -> int:
        return self.cls.shape[0]

    def flat(self) -> tuple[Tensor, Tensor, Tensor | None]:
        """(B, M) logits, (B, M, 7) residuals, (B, M, 2) direction logits; M = H * W * A."""
        b, a, h, w = self.cls.shape
        cls = self.cls.permute(0, 2, 3, 1).reshape(b, h * w * a)
        reg = self.reg.permute(0, 2, 3, 1).reshape(b, h * w * a, 7)
        dr = None
        if self.dir is not None:
            dr = self.dir.permute(0, 2, 3, 1).reshape(b, h * w * a, 2)
        return cls, reg, dr

    def select(self, index: Tensor | slice) -> HeadOutput:
        """The head output of a subset of the batch."""
        return HeadOutput(self.cls[index], self.reg[index],
                          None if self.dir is None else self.dir[index])


@dataclass
class Detections:
    """Boxes (K, 7) (x, y, z, l, w, h, yaw) in the height-normalized ego frame, scores (K,)."""

    boxes: Tensor
    scores: Tensor

    def __len__(self) -> int:
        return int(self.boxes.shape[0])


class AnchorHead(nn.Module):
    def __init__(self, in_channels: int, num_anchors: int, cfg: HeadConfig,
                 prior_prob: float = 0.01) -> None:
        super().__init__()
        self.num_anchors = num_anchors
        self.cls = nn.Conv2d(in_channels, num_anchors, 1)
        self.reg = nn.Conv2d(in_channels, num_anchors * 7, 1)
        self.dir = nn.Conv2d(in_channels, num_anchors * 2, 1) if cfg.direction_classifier else None
        # Focal-loss prior: start every anchor at p = 0.01 so early training is not swamped.
        nn.init.constant_(self.cls.bias, -math.log((1 - prior_prob) / prior_prob))
        nn.init.normal_(self.reg.weight, std=0.001)
        nn.init.zeros_(self.reg.bias)

    def forward(self, x: Tensor) -> HeadOutput:
        # Each 1x1 conv as one GEMM that writes (B, H, W, channels) memory: ``flat`` (the loss,
        # decoding) then reads the maps without a transposing copy (which cost more than the
        # convolutions), and there is no single-thread slow_conv2d path for 1x1 kernels.
        return HeadOutput(conv1x1_nhwc(self.cls, x), conv1x1_nhwc(self.reg, x),
                          None if self.dir is None else conv1x1_nhwc(self.dir, x))

    def forward_reference(self, x: Tensor) -> HeadOutput:
        """The plain ``nn.Conv2d`` calls (for tests)."""
        return HeadOutput(self.cls(x), self.reg(x), None if self.dir is None else self.dir(x))


def empty_detections(device: torch.device | str = "cpu") -> Detections:
    return Detections(torch.zeros(0, 7, device=device), torch.zeros(0, device=device))
