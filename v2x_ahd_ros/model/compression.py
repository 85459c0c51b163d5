"""Channel compression for the wire (paper eq. 2-4): 1x1 conv C -> C/ratio, 1x1 conv back.

The compressed map is exactly what the feature message carries (the node casts it to the wire
dtype, fp16 by default); decompression runs on the receiver before warping and fusion.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from ..config import CompressionConfig


class Compressor(nn.Module):
    """``compress``: (A, C, H, W) -> (A, C/ratio, H, W); ``decompress``: the way back.

    Both sides are a 1x1 convolution followed by BatchNorm and ReLU (no spatial mixing, so the
    wire tensor stays aligned with the sender's BEV grid cell by cell).
    """

    def __init__(self, channels: int, cfg: CompressionConfig) -> None:
        super().__init__()
        if channels % cfg.ratio:
            raise ValueError(f"compression.ratio {cfg.ratio} does not divide {channels} channels")
        self.channels = channels
        self.wire_channels = channels // cfg.ratio
        self.encoder = nn.Sequential(
            nn.Conv2d(channels, self.wire_channels, 1, bias=False),
            nn.BatchNorm2d(self.wire_channels, eps=1e-3),
            nn.ReLU(),
        )
        self.decoder = nn.Sequential(
            nn.Conv2d(self.wire_channels, channels, 1, bias=False),
            nn.BatchNorm2d(channels, eps=1e-3),
            nn.ReLU(),
        )

    def compress(self, feature: Tensor) -> Tensor:
        if feature.dim() != 4 or feature.shape[1] != self.channels:
            raise ValueError(
                f"compress: expected (A, {self.channels}, H, W), got {tuple(feature.shape)}")
        # The agent side hands over the neck's channels-last map as it is (copying it to the
        # standard layout costs more than this convolution); the wire map leaves standard.
        return self.encoder(feature).contiguous()

    def decompress(self, compressed: Tensor) -> Tensor:
        if compressed.dim() != 4 or compressed.shape[1] != self.wire_channels:
            raise ValueError(
                f"decompress: expected (A, {self.wire_channels}, H, W), "
                f"got {tuple(compressed.shape)}"
            )
        return self.decoder(compressed.float())

    def forward(self, feature: Tensor) -> Tensor:
        return self.decompress(self.compress(feature))


def wire_dtype(cfg: CompressionConfig) -> torch.dtype:
    return {"float16": torch.float16, "float32": torch.float32}[cfg.wire_dtype]
