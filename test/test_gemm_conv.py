"""The matrix-product forms of the 1x1 convolution and of the neck's upsampling equal the
torch modules; the neck and the compressor without autograd (channels-last input) equal their
autograd forward, and the wire map leaves in the standard layout."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from v2x_ahd_ros.config import CompressionConfig
from v2x_ahd_ros.model.compression import Compressor
from v2x_ahd_ros.model.gemm_conv import conv1x1_nhwc, is_patch_deconv, patch_deconv_nhwc
from v2x_ahd_ros.model.neck import DeconvNeck


def _randomize_bn(module: nn.Module, seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    for m in module.modules():
        if isinstance(m, nn.BatchNorm2d):
            n = m.num_features
            m.running_mean.copy_(torch.rand(n, generator=g) - 0.5)
            m.running_var.copy_(torch.rand(n, generator=g) + 0.5)
            m.weight.data.copy_(torch.rand(n, generator=g) + 0.5)
            m.bias.data.copy_(torch.rand(n, generator=g) - 0.5)


@pytest.mark.parametrize("k", [2, 4, 8])
@pytest.mark.parametrize("bias", [False, True])
@pytest.mark.parametrize("channels_last", [False, True])
def test_patch_deconv_equals_conv_transpose(k, bias, channels_last):
    torch.manual_seed(k)
    conv = nn.ConvTranspose2d(6, 5, k, stride=k, bias=bias)
    x = torch.randn(2, 6, 3, 7)
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    assert is_patch_deconv(conv)
    y = patch_deconv_nhwc(conv, x)
    assert y.is_contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(y, conv(x), atol=1e-5, rtol=1e-5)


def test_is_patch_deconv_refuses_overlapping_kernels():
    assert not is_patch_deconv(nn.ConvTranspose2d(4, 4, 3, stride=2))
    assert not is_patch_deconv(nn.ConvTranspose2d(4, 4, 2, stride=2, padding=1))
    assert not is_patch_deconv(nn.Conv2d(4, 4, 2, stride=2))


@pytest.mark.parametrize("bias", [False, True])
def test_conv1x1_equals_conv2d(bias):
    torch.manual_seed(1)
    conv = nn.Conv2d(7, 3, 1, bias=bias)
    x = torch.randn(2, 7, 5, 4).contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(conv1x1_nhwc(conv, x), conv(x), atol=1e-5, rtol=1e-5)


def test_neck_and_compressor_inference_equal_their_autograd_forward():
    # strides 2 (a strided conv), 4 (1x1), 8 and 16 (upsampling) -> output stride 4
    neck = DeconvNeck([8, 16, 16, 12], [2, 4, 8, 16], 24, 4).eval()
    comp = Compressor(24, CompressionConfig(ratio=4)).eval()
    _randomize_bn(neck, 2)
    _randomize_bn(comp, 3)
    g = torch.Generator().manual_seed(4)
    shapes = zip([8, 16, 16, 12], [2, 4, 8, 16], strict=True)
    maps = [torch.randn(2, c, 32 // s, 48 // s, generator=g).contiguous(
        memory_format=torch.channels_last) for c, s in shapes]
    ref = neck(maps)                              # grad enabled: the modules' own forward
    ref_wire = comp.compress(ref)
    with torch.no_grad():
        fast = neck(maps)
        wire = comp.compress(fast)
    torch.testing.assert_close(fast, ref.detach(), atol=1e-5, rtol=1e-5)
    assert wire.is_contiguous()
    torch.testing.assert_close(wire, ref_wire.detach(), atol=1e-5, rtol=1e-5)
