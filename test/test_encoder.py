"""Encoder contract: shapes per stage (paper Table 1 layout and a compact grid), occupancy,
backbone registry, batch independence, empty input."""

from __future__ import annotations

import types

import numpy as np
import pytest
import torch

from v2x_ahd_ros.config import ConfigError, EncoderConfig, GridSpec, PillarConfig
from v2x_ahd_ros.model.backbones import BACKBONES, SparePillarBackbone, build_backbone
from v2x_ahd_ros.model.encoder import Encoder, EncoderOutput, build_encoder
from v2x_ahd_ros.model.sparse_conv import SparseConv2d, SparseTensor, SubMConv2d

PAPER_GRID = GridSpec()  # 704 x 192 cells
COMPACT_GRID = GridSpec(x_range=(-51.2, 51.2), y_range=(-25.6, 25.6), voxel=(0.4, 0.4))
TINY_GRID = GridSpec(x_range=(-12.8, 12.8), y_range=(-6.4, 6.4), voxel=(0.4, 0.4))  # 64 x 32
# Table 1 of the paper: student Conv1 = 2 SubM; Conv2-4 = strided + 1 SubM; Conv5 = 2 dense convs
PAPER_STUDENT = EncoderConfig(stage_layers=(2, 1, 1, 1), dense_layers=2)
PAPER_TEACHER = EncoderConfig(stage_layers=(2, 2, 2, 2), dense_layers=3)
COMPACT_STUDENT = EncoderConfig(stage_channels=(16, 32, 64, 128), stage_layers=(1, 1, 1, 1),
                                dense_channels=128, dense_layers=2, neck_channels=128)


def cloud(n: int, batch_size: int, grid: GridSpec, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    lo = torch.tensor([grid.x_range[0], grid.y_range[0], grid.z_range[0]])
    hi = torch.tensor([grid.x_range[1], grid.y_range[1], grid.z_range[1]])
    xyz = lo + torch.rand(n, 3, generator=g) * (hi - lo) * 1.05 - 0.025 * (hi - lo)
    b = torch.randint(0, batch_size, (n, 1), generator=g).float()
    return torch.cat((b, xyz, torch.rand(n, 1, generator=g)), 1)


def conv_counts(stage: torch.nn.Module) -> tuple[int, int]:
    mods = list(stage.modules())
    return (sum(isinstance(m, SparseConv2d) for m in mods),
            sum(isinstance(m, SubMConv2d) for m in mods))


def test_paper_table1_layout_and_shapes_per_stage():
    torch.manual_seed(0)
    enc = build_encoder(PAPER_STUDENT, PillarConfig(), PAPER_GRID).eval()
    assert isinstance(enc, Encoder) and enc.out_channels == 384 and enc.stride == 4
    bb = enc.backbone
    assert isinstance(bb, SparePillarBackbone)
    assert [conv_counts(s) for s in bb.stages] == [(0, 2), (1, 1), (1, 1), (1, 1)]
    assert sum(isinstance(m, torch.nn.Conv2d) for m in bb.dense.modules()) == 2
    teacher = build_encoder(PAPER_TEACHER, PillarConfig(), PAPER_GRID)
    assert [conv_counts(s) for s in teacher.backbone.stages] == [(0, 2), (1, 2), (1, 2), (1, 2)]
    assert sum(isinstance(m, torch.nn.Conv2d) for m in teacher.backbone.dense.modules()) == 3

    pts = cloud(3000, 1, PAPER_GRID, seed=1)
    with torch.no_grad():
        p = enc.pillarize(pts, 1)
        x = enc.backbone_input(p, enc.pfn(p))
        sparse = bb.forward_sparse(x)
        maps = bb(x)
        out = enc(pts, 1)
    # Table 1 output sizes [C, H, W]
    assert [(s.features.shape[1], *s.spatial_shape) for s in sparse] == [
        (32, 192, 704), (64, 96, 352), (128, 48, 176), (256, 24, 88)]
    assert [tuple(m.shape) for m in maps] == [(1, 128, 48, 176), (1, 256, 24, 88),
                                            (1, 256, 12, 44)]
    assert bb.out_strides == (4, 8, 16)
    assert isinstance(out, EncoderOutput)
    assert out.feature.shape == (1, 384, 48, 176) and out.occupancy.shape == (1, 1, 48, 176)
    assert out.feature.is_contiguous() and out.feature.dtype == torch.float32


def occupancy_from_points(pts: torch.Tensor, batch_size: int, grid: GridSpec, stride: int):
    p = pts.numpy().astype(np.float64)
    (x0, x1), (y0, y1), (z0, z1) = grid.x_range, grid.y_range, grid.z_range
    ok = (p[:, 1] >= x0) & (p[:, 1] < x1) & (p[:, 2] >= y0) & (p[:, 2] < y1)
    ok &= (p[:, 3] >= z0) & (p[:, 3] < z1)
    p = p[ok]
    col = np.floor((p[:, 1] - x0) / grid.voxel[0]).astype(int) // stride
    row = np.floor((p[:, 2] - y0) / grid.voxel[1]).astype(int) // stride
    h, w = grid.feature_shape(stride)
    occ = np.zeros((batch_size, h, w))
    occ[p[:, 0].astype(int), row, col] = 1
    return occ


@pytest.mark.parametrize("backbone", ["spare_pillar", "point_pillar"])
def test_compact_config_shapes_and_occupancy_match_points(backbone):
    cfg = EncoderConfig(**{**COMPACT_STUDENT.__dict__, "backbone": backbone})
    enc = build_encoder(cfg, PillarConfig(), COMPACT_GRID).eval()
    pts = cloud(2500, 2, COMPACT_GRID, seed=2)
    with torch.no_grad():
        out = enc(pts, 2)
    assert out.feature.shape == (2, 128, 32, 64)
    assert out.occupancy.dtype == torch.float32
    assert np.array_equal(out.occupancy[:, 0].numpy(),
                          occupancy_from_points(pts, 2, COMPACT_GRID, 4))


@pytest.mark.parametrize("backbone", ["spare_pillar", "point_pillar"])
def test_every_parameter_gets_a_gradient(backbone):
    cfg = EncoderConfig(**{**COMPACT_STUDENT.__dict__, "backbone": backbone})
    enc = build_encoder(cfg, PillarConfig(), TINY_GRID).train()
    out = enc(cloud(1500, 2, TINY_GRID, seed=5), 2)
    assert out.feature.shape == (2, 128, 8, 16)
    (out.feature ** 2).mean().backward()
    no_grad = [n for n, q in enc.named_parameters() if q.grad is None or not q.grad.abs().sum()]
    assert not no_grad, f"parameters without gradient: {no_grad}"


def test_batch_items_are_independent_in_eval_mode():
    enc = build_encoder(COMPACT_STUDENT, PillarConfig(), TINY_GRID).eval()
    pts = cloud(1000, 2, TINY_GRID, seed=3)
    with torch.no_grad():
        both = enc(pts, 2).feature
        only1 = pts[pts[:, 0] == 1].clone()
        only1[:, 0] = 0
        alone = enc(only1, 1).feature
    torch.testing.assert_close(both[1:], alone, atol=1e-5, rtol=1e-5)


def test_empty_input_gives_zero_occupancy():
    enc = build_encoder(COMPACT_STUDENT, PillarConfig(), TINY_GRID).train()
    out = enc(torch.zeros(0, 5), 2)
    assert out.feature.shape == (2, 128, 8, 16)
    assert out.occupancy.sum() == 0
    out.feature.sum().backward()


def test_point_pillar_backbone_same_contract_other_stride():
    cfg = EncoderConfig(backbone="point_pillar", neck_channels=96, neck_stride=2)
    enc = build_encoder(cfg, PillarConfig(), TINY_GRID).eval()
    assert enc.backbone.out_strides == (2, 4, 8) and enc.stride == 2
    with torch.no_grad():
        out = enc(cloud(500, 1, TINY_GRID, seed=4), 1)
    assert out.feature.shape == (1, 96, 16, 32) and out.occupancy.shape == (1, 1, 16, 32)


def test_unknown_backbone_lists_valid_names():
    assert {"spare_pillar", "point_pillar"} <= set(BACKBONES)
    # the config rejects it first ...
    with pytest.raises(ConfigError, match="backbone: 'voxelnet' is not one of"):
        EncoderConfig(backbone="voxelnet")
    # ... and the registry itself names the valid backbones for any config-like object
    cfg = types.SimpleNamespace(**{**EncoderConfig().__dict__, "backbone": "voxelnet"})
    with pytest.raises(ConfigError, match="unknown backbone 'voxelnet'; valid backbones: "
                                          "point_pillar, spare_pillar"):
        build_backbone(cfg, 64, COMPACT_GRID)


def test_bad_encoder_configs_are_rejected():
    with pytest.raises(ConfigError, match="not divisible by stride 16"):
        build_encoder(EncoderConfig(), PillarConfig(),
                      GridSpec(x_range=(-12.8, 12.8), y_range=(-4.8, 4.8)))
    with pytest.raises(ConfigError, match="stage 1 needs >= 1 SubM layer"):
        build_encoder(EncoderConfig(stage_layers=(0, 1, 1, 1)), PillarConfig(), COMPACT_GRID)
    with pytest.raises(ValueError, match="expected 2 input channels, got 3"):
        SubMConv2d(2, 4, backend="torch")(
            SparseTensor(torch.zeros(1, 3), torch.zeros(1, 3, dtype=torch.long), (4, 4), 1))


def test_neck_splits_channels_that_do_not_divide_evenly():
    enc = build_encoder(COMPACT_STUDENT, PillarConfig(), COMPACT_GRID)
    widths = [b[0].out_channels for b in enc.neck.branches]
    assert widths == [43, 43, 42]


def test_autocast_and_float64_points_run_forward_and_backward():
    # the custom autograd Functions must see one dtype under AMP (CUDA fp16 in training; CPU
    # bf16 autocast exercises the same code path here)
    enc = build_encoder(COMPACT_STUDENT, PillarConfig(), TINY_GRID).train()
    pts = cloud(1500, 2, TINY_GRID, seed=6)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = enc(pts, 2)
    assert out.feature.dtype == torch.bfloat16 and out.feature.shape == (2, 128, 8, 16)
    out.feature.float().pow(2).mean().backward()
    assert all(q.grad is not None and q.grad.dtype == torch.float32 for q in enc.parameters())
    enc.eval()
    with torch.no_grad():
        a = enc(pts, 2).feature
        b = enc(pts.double(), 2).feature
    torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)
