"""The per-agent BEV encoder: pillarize -> PFN -> backbone -> neck (``build_encoder``).

Input points (N, 5) = [sample index, x, y, z, intensity] in the height-normalized sensor frame;
output a (B, C, H/stride, W/stride) feature (row = y index from y_min, col = x index from x_min)
and the matching 0/1 occupancy (any pillar in the feature cell).
"""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor, nn

from v2x_ahd_ros.config import ConfigError, EncoderConfig, GridSpec, PillarConfig
from v2x_ahd_ros.model.backbones import build_backbone
from v2x_ahd_ros.model.neck import DeconvNeck
from v2x_ahd_ros.model.pillars import (
    PillarFeatureNet,
    Pillars,
    occupancy_map,
    pillarize,
    scatter_to_bev,
)
from v2x_ahd_ros.model.sparse_conv import SparseTensor


@dataclass
class EncoderOutput:
    feature: Tensor  # (B, out_channels, H/stride, W/stride), standard (contiguous) layout
    occupancy: Tensor  # (B, 1, H/stride, W/stride) float 0/1


class Encoder(nn.Module):
    out_channels: int
    stride: int

    def __init__(self, cfg: EncoderConfig, pillars: PillarConfig, grid: GridSpec) -> None:
        super().__init__()
        self.cfg, self.pillar_cfg, self.grid = cfg, pillars, grid
        self.pfn = PillarFeatureNet(grid, pillars.pfn_channels)
        self.backbone = build_backbone(cfg, pillars.pfn_channels, grid)
        for s in (*self.backbone.out_strides, cfg.neck_stride):
            try:
                grid.feature_shape(s)
            except ConfigError as exc:
                raise ConfigError(f"encoder ({cfg.backbone}, neck_stride {cfg.neck_stride}): "
                                  f"{exc}") from None
        self.neck = DeconvNeck(
            self.backbone.out_channels, self.backbone.out_strides, cfg.neck_channels,
            cfg.neck_stride,
        )
        self.out_channels = cfg.neck_channels
        self.stride = cfg.neck_stride

    def pillarize(self, points: Tensor, batch_size: int) -> Pillars:
        return pillarize(points, batch_size, self.grid, self.pillar_cfg)

    def backbone_input(self, p: Pillars, pillar_features: Tensor) -> SparseTensor | Tensor:
        if self.backbone.input_kind == "sparse":
            return SparseTensor(pillar_features, p.coords, p.shape_hw, p.batch_size)
        return scatter_to_bev(pillar_features, p.coords, p.batch_size, p.shape_hw,
                              channels_last=self.backbone.channels_last)

    def forward(self, points: Tensor, batch_size: int) -> EncoderOutput:
        p = self.pillarize(points, batch_size)
        maps = self.backbone(self.backbone_input(p, self.pfn(p)))
        feature = self.neck(maps).contiguous()
        occupancy = occupancy_map(p.coords, batch_size, p.shape_hw, self.stride, feature.dtype)
        return EncoderOutput(feature=feature, occupancy=occupancy)


def build_encoder(cfg: EncoderConfig, pillars: PillarConfig, grid: GridSpec) -> Encoder:
    """The encoder for one config subtree (``student`` or ``teacher``)."""
    return Encoder(cfg, pillars, grid)


__all__ = ["Encoder", "EncoderOutput", "build_encoder"]
