"""BEV backbones behind a small name -> class registry.

- ``spare_pillar``: the paper's Spare Pillar encoder (Table 1). Sparse stages at strides
  1/2/4/8 with ``stage_channels``: stage 1 is ``stage_layers[0]`` submanifold 3x3 layers on the
  pillar grid; stage i > 1 is a strided (2) sparse 3x3 conv followed by ``stage_layers[i]``
  SubM layers. Then the last sparse stage goes dense and a dense stage at stride 16
  (``dense_layers`` 3x3 convs, the first with stride 2). Outputs (dense maps) at strides
  4, 8, 16 for the neck.
- ``point_pillar``: the dense PointPillars / OpenCOOD BEV backbone (blocks of [3, 5, 5] 3x3
  convs, 64/128/256 channels, strides 2/4/8) on the scattered pseudo-image.

Every backbone exposes ``input_kind`` ("sparse": takes a SparseTensor; "dense": a (B, C, H, W)
pseudo-image), ``out_strides`` and ``out_channels`` (of the maps it returns, in that order).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor, nn

from v2x_ahd_ros.config import ConfigError, EncoderConfig, GridSpec
from v2x_ahd_ros.model.sparse_conv import SparseTensor, sparse_block

BACKBONES: dict[str, type[Backbone]] = {}


def register_backbone(name: str) -> Callable[[type[Backbone]], type[Backbone]]:
    def deco(cls: type[Backbone]) -> type[Backbone]:
        if name in BACKBONES:
            raise ValueError(f"backbone {name!r} is registered twice")
        BACKBONES[name] = cls
        cls.name = name
        return cls

    return deco


def build_backbone(cfg: EncoderConfig, in_channels: int, grid: GridSpec) -> Backbone:
    """The backbone named by ``cfg.backbone``; unknown names list the valid ones."""
    cls = BACKBONES.get(cfg.backbone)
    if cls is None:
        raise ConfigError(
            f"backbone: unknown backbone {cfg.backbone!r}; valid backbones: "
            f"{', '.join(sorted(BACKBONES))}"
        )
    return cls.from_config(cfg, in_channels, grid)


def conv_bn_relu(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(cout, eps=1e-3),
        nn.ReLU(inplace=True),
    )


class Backbone(nn.Module):
    name: str = ""
    input_kind: str = "dense"
    channels_last: bool = True  # memory format of the dense maps (a run-time switch)
    out_strides: tuple[int, ...] = ()
    out_channels: tuple[int, ...] = ()

    @classmethod
    def from_config(cls, cfg: EncoderConfig, in_channels: int, grid: GridSpec) -> Backbone:
        raise NotImplementedError


@register_backbone("spare_pillar")
class SparePillarBackbone(Backbone):
    input_kind = "sparse"

    def __init__(
        self,
        in_channels: int,
        stage_channels: tuple[int, ...] = (32, 64, 128, 256),
        stage_layers: tuple[int, ...] = (2, 1, 1, 1),
        dense_channels: int = 256,
        dense_layers: int = 2,
        backend: str = "auto",
        num_outputs: int = 3,
    ) -> None:
        super().__init__()
        if len(stage_channels) != len(stage_layers) or not stage_channels:
            raise ConfigError(
                f"stage_channels {stage_channels} and stage_layers {stage_layers} must be "
                f"non-empty and of equal length"
            )
        if stage_layers[0] < 1 or min(stage_layers) < 0:
            raise ConfigError(
                f"stage_layers {stage_layers}: stage 1 needs >= 1 SubM layer, others >= 0"
            )
        if dense_layers < 0:
            raise ConfigError(f"dense_layers must be >= 0, got {dense_layers}")
        self.stages = nn.ModuleList()
        cin = in_channels
        for i, (c, n) in enumerate(zip(stage_channels, stage_layers, strict=True)):
            layers: list[nn.Module] = []
            if i > 0:
                layers.append(sparse_block(cin, c, subm=False, backend=backend))
                cin = c
            for _ in range(n):
                layers.append(sparse_block(cin, c, subm=True, backend=backend,
                                           indice_key=f"subm{i + 1}"))
                cin = c
            self.stages.append(nn.Sequential(*layers))
        self.stage_strides = tuple(2**i for i in range(len(stage_channels)))
        self.dense = nn.Sequential(*(
            conv_bn_relu(stage_channels[-1] if j == 0 else dense_channels, dense_channels,
                         stride=2 if j == 0 else 1)
            for j in range(dense_layers)
        ))
        strides = list(self.stage_strides)
        chans = list(stage_channels)
        if dense_layers:
            strides.append(2 * strides[-1])
            chans.append(dense_channels)
        k = min(num_outputs, len(strides))
        self.out_strides = tuple(strides[-k:])
        self.out_channels = tuple(chans[-k:])
        self._first_out = len(strides) - k  # index of the first map handed to the neck
        self.channels_last = True

    @classmethod
    def from_config(cls, cfg: EncoderConfig, in_channels: int, grid: GridSpec) -> Backbone:
        return cls(in_channels, tuple(cfg.stage_channels), tuple(cfg.stage_layers),
                   cfg.dense_channels, cfg.dense_layers, cfg.sparse_backend)

    def forward_sparse(self, x: SparseTensor) -> list[SparseTensor]:
        outs = []
        for stage in self.stages:
            x = stage(x)
            outs.append(x)
        return outs

    def forward(self, x: SparseTensor) -> list[Tensor]:
        sparse_outs = self.forward_sparse(x)
        n = len(sparse_outs)
        # densify each needed sparse map once (the last one may feed both neck and dense stage)
        need = set(range(self._first_out, n))
        if len(self.dense):
            need.add(n - 1)
        dense = {i: sparse_outs[i].to_dense(channels_last=self.channels_last) for i in need}
        maps = [dense[i] for i in range(self._first_out, n)]
        if len(self.dense):
            maps.append(self.dense(dense[n - 1]))
        return maps


@register_backbone("point_pillar")
class PointPillarBackbone(Backbone):
    """Dense PointPillars BEV backbone (OpenCOOD ``BaseBEVBackbone`` layout, no upsampling:
    the neck brings the three maps to the encoder's stride)."""

    input_kind = "dense"

    def __init__(
        self,
        in_channels: int,
        layer_nums: tuple[int, ...] = (3, 5, 5),
        layer_strides: tuple[int, ...] = (2, 2, 2),
        num_filters: tuple[int, ...] = (64, 128, 256),
    ) -> None:
        super().__init__()
        self.blocks = nn.ModuleList()
        cin, stride, strides = in_channels, 1, []
        for n, s, c in zip(layer_nums, layer_strides, num_filters, strict=True):
            self.blocks.append(nn.Sequential(
                conv_bn_relu(cin, c, stride=s), *(conv_bn_relu(c, c) for _ in range(n))
            ))
            cin, stride = c, stride * s
            strides.append(stride)
        self.out_strides = tuple(strides)
        self.out_channels = tuple(num_filters)
        self.channels_last = True

    @classmethod
    def from_config(cls, cfg: EncoderConfig, in_channels: int, grid: GridSpec) -> Backbone:
        return cls(in_channels)

    def forward(self, x: Tensor) -> list[Tensor]:
        fmt = torch.channels_last if self.channels_last else torch.contiguous_format
        x = x.contiguous(memory_format=fmt)
        maps = []
        for block in self.blocks:
            x = block(x)
            maps.append(x)
        return maps
