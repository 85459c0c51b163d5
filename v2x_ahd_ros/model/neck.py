"""Neck: brings multi-stride backbone maps to one stride and concatenates them.

One branch per input map: a transposed conv (kernel = stride = s_in / s_out) for coarser maps,
a 1x1 conv for maps already at the output stride, a strided conv (kernel = stride =
s_out / s_in) for finer ones; each + BN + ReLU. Branch widths split ``out_channels`` as evenly
as possible (e.g. 3 x 128 -> 384, as in the paper's 48 x 176 x 384 output on the 704 x 192 grid).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from v2x_ahd_ros.config import ConfigError
from v2x_ahd_ros.model.gemm_conv import conv1x1_nhwc, is_patch_deconv, patch_deconv_nhwc


def split_channels(total: int, parts: int) -> list[int]:
    """``total`` split into ``parts`` near-equal widths, the larger ones first."""
    base, extra = divmod(total, parts)
    return [base + (1 if i < extra else 0) for i in range(parts)]


class DeconvNeck(nn.Module):
    def __init__(
        self,
        in_channels: Sequence[int],
        in_strides: Sequence[int],
        out_channels: int,
        out_stride: int,
    ) -> None:
        super().__init__()
        if len(in_channels) != len(in_strides) or not in_channels:
            raise ConfigError(f"neck: {len(in_channels)} channel counts for {len(in_strides)} maps")
        if out_channels < len(in_channels):
            raise ConfigError(
                f"neck_channels: {out_channels} is fewer than the {len(in_channels)} neck branches"
            )
        self.in_strides = tuple(in_strides)
        self.out_channels = out_channels
        self.out_stride = out_stride
        self.branches = nn.ModuleList()
        widths = split_channels(out_channels, len(in_channels))
        for cin, s, cout in zip(in_channels, in_strides, widths, strict=True):
            conv: nn.Module
            if s > out_stride:
                if s % out_stride:
                    raise ConfigError(f"neck_stride: {out_stride} does not divide map stride {s}")
                f = s // out_stride
                conv = nn.ConvTranspose2d(cin, cout, f, stride=f, bias=False)
            elif s == out_stride:
                conv = nn.Conv2d(cin, cout, 1, bias=False)
            else:
                if out_stride % s:
                    raise ConfigError(f"neck_stride: map stride {s} does not divide {out_stride}")
                f = out_stride // s
                conv = nn.Conv2d(cin, cout, f, stride=f, bias=False)
            self.branches.append(
                nn.Sequential(conv, nn.BatchNorm2d(cout, eps=1e-3), nn.ReLU(inplace=True))
            )

    def forward(self, maps: Sequence[Tensor]) -> Tensor:
        if len(maps) != len(self.branches):
            raise ValueError(f"neck: expected {len(self.branches)} maps, got {len(maps)}")
        branch = self._branch_gemm if not torch.is_grad_enabled() else nn.Module.__call__
        return torch.cat([branch(b, m) for b, m in zip(self.branches, maps, strict=True)], dim=1)

    @staticmethod
    def _branch_gemm(branch: nn.Module, x: Tensor) -> Tensor:
        """Inference: the branch's convolution as one matrix product where it is one (an
        upsampling whose kernel equals its stride, a 1x1 conv), then its BN and ReLU."""
        conv = branch[0]
        if is_patch_deconv(conv):
            y = patch_deconv_nhwc(conv, x)
        elif isinstance(conv, nn.Conv2d) and conv.kernel_size == (1, 1) and conv.stride == (1, 1):
            y = conv1x1_nhwc(conv, x)
        else:
            y = conv(x)
        return branch[1:](y)
