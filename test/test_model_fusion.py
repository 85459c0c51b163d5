"""Fusion registry and methods: MSA masks, single agent, variable agent counts, max fusion."""

from __future__ import annotations

import math

import pytest
import torch

from v2x_ahd_ros.config import ConfigError, FusionConfig, GridSpec
from v2x_ahd_ros.model.fusion import (
    FusionInput,
    available_fusions,
    build_fusion,
    regroup,
    ungroup,
)

GRID = GridSpec(x_range=(-12.8, 12.8), y_range=(-6.4, 6.4), voxel=(0.4, 0.4))   # 64 x 32
STRIDE = 2
H, W = GRID.feature_shape(STRIDE)


def se2(x: float, y: float, yaw: float) -> torch.Tensor:
    T = torch.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    T[:2, :2] = torch.tensor([[c, -s], [s, c]])
    T[0, 3], T[1, 3] = x, y
    return T


def run(m, feats, record_len, T):
    return m(FusionInput.build(feats, record_len, T, GRID, STRIDE))


@pytest.fixture
def msa() -> torch.nn.Module:
    torch.manual_seed(0)
    return build_fusion(FusionConfig.of("msa", dim=16, heads=3), 24).eval()


def test_registry_lists_valid_names_on_unknown():
    assert {"msa", "max"} <= set(available_fusions())
    with pytest.raises(ConfigError) as err:
        build_fusion(FusionConfig(method="v2vnet"), 8)
    msg = str(err.value)
    assert "fusion.method" in msg and "v2vnet" in msg and "max" in msg and "msa" in msg


def test_msa_head_split_when_dim_not_divisible():
    m = build_fusion(FusionConfig.of("msa", dim=256, heads=3), 384)
    assert (m.heads, m.head_dim, m.out_channels) == (3, 85, 256)
    assert m.w_q.out_features == 255 and m.w_o.in_features == 255 and m.w_o.out_features == 256
    assert m.scale == pytest.approx(1 / math.sqrt(85))
    # Q, K, V are distinct projections.
    assert len({id(m.w_q.weight), id(m.w_k.weight), id(m.w_v.weight)}) == 3
    assert not torch.equal(m.w_q.weight, m.w_k.weight)


def test_single_agent_is_its_own_feature_through_the_projections(msa):
    x = torch.randn(1, 24, H, W)
    out = run(msa, x, torch.tensor([1]), torch.eye(4)[None])
    tokens = x[0].permute(1, 2, 0)                                   # (H, W, C)
    ref = msa.proj(msa.w_o(msa.w_v(msa.neck(tokens)))).permute(2, 0, 1)
    assert out.shape == (1, 16, H, W)
    assert torch.allclose(out[0], ref, atol=1e-5)


def test_absent_and_out_of_view_agents_change_nothing(msa):
    ego_a, other, ego_b = torch.randn(3, 24, H, W).unbind(0)
    # Batch: sample 0 = ego_a + an agent 500 m away (no overlap), sample 1 = ego_b alone
    # (padded to 2 slots inside the module).
    feats = torch.stack([ego_a, other, ego_b])
    T = torch.stack([torch.eye(4), se2(500.0, 0.0, 0.0), torch.eye(4)])
    out = run(msa, feats, torch.tensor([2, 1]), T)
    alone_a = run(msa, ego_a[None], torch.tensor([1]), torch.eye(4)[None])
    alone_b = run(msa, ego_b[None], torch.tensor([1]), torch.eye(4)[None])
    assert torch.allclose(out[0], alone_a[0], atol=1e-5)
    assert torch.allclose(out[1], alone_b[0], atol=1e-5)


def test_overlapping_agent_changes_only_its_view(msa):
    ego, other = torch.randn(2, 24, H, W).unbind(0)
    width = GRID.x_range[1] - GRID.x_range[0]
    T = torch.stack([torch.eye(4), se2(width / 2, 0.0, 0.0)])        # covers the front half
    out = run(msa, torch.stack([ego, other]), torch.tensor([2]), T)[0]
    alone = run(msa, ego[None], torch.tensor([1]), torch.eye(4)[None])[0]
    same = torch.isclose(out, alone, atol=1e-5).all(dim=0)           # (H, W)
    assert bool(same[:, : W // 2 - 1].all())                         # rear half: untouched
    assert not bool(same[:, W // 2 + 1:].any())                      # front half: fused


def test_variable_agent_counts_match_separate_runs(msa):
    torch.manual_seed(3)
    counts = [3, 1, 2]
    feats = torch.randn(sum(counts), 24, H, W)
    T = torch.stack([torch.eye(4), se2(2.0, 1.0, 0.3), se2(-3.0, 0.5, -0.4),
                     torch.eye(4), torch.eye(4), se2(1.5, -1.0, 1.0)])
    out = run(msa, feats, torch.tensor(counts), T)
    start = 0
    for b, n in enumerate(counts):
        ref = run(msa, feats[start:start + n], torch.tensor([n]), T[start:start + n])
        assert torch.allclose(out[b], ref[0], atol=1e-5)
        start += n
    # Order of the non-ego agents does not matter (attention is a set operation).
    perm = torch.tensor([0, 2, 1])
    ref = run(msa, feats[:3][perm], torch.tensor([3]), T[:3][perm])
    assert torch.allclose(out[0], ref[0], atol=1e-5)


def test_max_fusion_is_masked_elementwise_max():
    m = build_fusion(FusionConfig(method="max"), 4)
    a, b = torch.randn(2, 4, H, W).unbind(0)
    out = run(m, torch.stack([a, b]), torch.tensor([2]), torch.eye(4).repeat(2, 1, 1))
    assert torch.equal(out[0], torch.maximum(a, b))
    far = torch.stack([torch.eye(4), se2(0.0, 300.0, 0.0)])
    out = run(m, torch.stack([a, b + 100]), torch.tensor([2]), far)
    assert torch.equal(out[0], a)                                    # out of view: never wins
    assert m.out_channels == 4 and sum(p.numel() for p in m.parameters()) == 0


def test_regroup_round_trip_and_errors(msa):
    x = torch.arange(6.0).view(6, 1)
    padded, present = regroup(x, torch.tensor([3, 1, 2]))
    assert padded.shape == (3, 3, 1) and present.tolist() == [[1, 1, 1], [1, 0, 0], [1, 1, 0]]
    assert torch.equal(ungroup(padded, torch.tensor([3, 1, 2])), x)
    with pytest.raises(ValueError, match="record_len"):
        run(msa, torch.randn(2, 24, H, W), torch.tensor([3]), torch.eye(4).repeat(2, 1, 1))
    with pytest.raises(ValueError, match="grid/stride"):
        run(msa, torch.randn(1, 24, H + 1, W), torch.tensor([1]), torch.eye(4)[None])


def test_msa_backward_reaches_every_projection(msa):
    msa.train()
    x = torch.randn(3, 24, H, W, requires_grad=True)
    T = torch.stack([torch.eye(4), se2(1.0, 0.0, 0.2), torch.eye(4)])
    run(msa, x, torch.tensor([2, 1]), T).square().mean().backward()
    for name, p in msa.named_parameters():
        assert p.grad is not None and float(p.grad.abs().sum()) > 0, name
    assert float(x.grad[1].abs().sum()) > 0
