"""Convolutions that are one matrix product, written as one (``torch.bmm`` / ``torch.mm``).

On this CPU: a 1x1 convolution has no single-thread fast path (``slow_conv2d``), and a
transposed convolution whose kernel equals its stride (the neck's upsampling) runs as a general
``slow_conv_transpose2d`` though no two input cells write the same output cell; the matrix
product of the neck's 8x upsampling takes 1.45 ms against the module's 2.67 ms (compact_v2, one
KITTI sweep, one thread; the 2x and 4x ones are even). Both read and write the channels-last
layout (B, H, W, C) that the backbone uses. Same sums as the modules (tests compare them); the
modules keep their weights, so checkpoints do not change.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


def conv1x1_nhwc(conv: nn.Conv2d, x: Tensor) -> Tensor:
    """``conv(x)`` for a 1x1, stride-1 ``conv``: (B, C, H, W) -> (B, C_out, H, W) whose memory is
    (B, H, W, C_out) (channels_last). Reads ``x`` in either layout without copying it."""
    b, c, h, w = x.shape
    cout = conv.out_channels
    xt = x.permute(0, 2, 3, 1).reshape(b, h * w, c)          # a view for NCHW and NHWC alike
    wt = conv.weight.view(cout, c).t().expand(b, c, cout)
    y = torch.bmm(xt, wt) if conv.bias is None else torch.baddbmm(conv.bias, xt, wt)
    return y.view(b, h, w, cout).permute(0, 3, 1, 2)


def is_patch_deconv(conv: nn.Module) -> bool:
    """A transposed convolution that writes one disjoint k x k patch per input cell."""
    return (isinstance(conv, nn.ConvTranspose2d) and conv.kernel_size == conv.stride
            and conv.padding == (0, 0) and conv.output_padding == (0, 0)
            and conv.dilation == (1, 1) and conv.groups == 1)


def patch_deconv_nhwc(conv: nn.ConvTranspose2d, x: Tensor) -> Tensor:
    """``conv(x)`` for ``is_patch_deconv(conv)``: (B, C, H, W) -> (B, C_out, H k, W k) in the
    channels_last layout: each cell's C values times the (C, k, k, C_out) weight is its patch."""
    b, c, h, w = x.shape
    kh, kw = conv.kernel_size
    cout = conv.out_channels
    xt = x.permute(0, 2, 3, 1).reshape(b * h * w, c)
    wt = conv.weight.permute(0, 2, 3, 1).reshape(c, kh * kw * cout)      # [Cin, Cout, kh, kw]
    y = torch.mm(xt, wt).view(b, h, w, kh, kw, cout)
    y = y.permute(0, 1, 3, 2, 4, 5).reshape(b, h * kh, w * kw, cout)      # the one copy
    if conv.bias is not None:
        y = y + conv.bias
    return y.permute(0, 3, 1, 2)
