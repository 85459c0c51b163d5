"""Fusion registry and methods: MSA masks, single agent, variable agent counts, max fusion."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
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
        build_fusion(FusionConfig(method="nosuchnet"), 8)
    msg = str(err.value)
    assert "fusion.method" in msg and "nosuchnet" in msg and "max" in msg and "msa" in msg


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


def test_msa_identity_init_starts_as_the_ego_alone_and_a_convex_mix_of_agents():
    torch.manual_seed(0)
    m = build_fusion(FusionConfig.of("msa", dim=24, heads=2, init="identity"), 24).eval()
    ego, other = torch.randn(24, H, W), torch.randn(24, H, W)
    alone = run(m, ego[None], torch.tensor([1]), torch.eye(4)[None])[0]
    assert torch.allclose(alone, ego, atol=1e-5)        # a warm-started head reads its input
    both = run(m, torch.stack([ego, other]), torch.tensor([2]), torch.eye(4).expand(2, 4, 4))[0]
    # Each output channel lies between the two agents' values (per head, a softmax mix).
    lo, hi = torch.minimum(ego, other), torch.maximum(ego, other)
    assert bool(((both >= lo - 1e-5) & (both <= hi + 1e-5)).all())
    assert not torch.allclose(both, ego, atol=1e-3)
    # The default init is not an identity, and identity needs matching widths.
    default = build_fusion(FusionConfig.of("msa", dim=24, heads=2), 24).eval()
    assert not torch.allclose(run(default, ego[None], torch.tensor([1]), torch.eye(4)[None])[0],
                              ego, atol=1e-2)
    with pytest.raises(ConfigError, match="identity"):
        build_fusion(FusionConfig.of("msa", dim=16, heads=2, init="identity"), 24)
    with pytest.raises(ConfigError, match="init"):
        FusionConfig.of("msa", init="zeros")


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


def test_regroup_without_padding_is_a_view_with_the_same_values():
    x = torch.arange(12.0).view(6, 2)
    padded, present = regroup(x, torch.tensor([3, 3]))
    assert padded.shape == (2, 3, 2) and bool(present.all())
    assert padded.data_ptr() == x.data_ptr()
    assert torch.equal(ungroup(padded, torch.tensor([3, 3])), x)


@pytest.mark.parametrize("dim, heads", [(16, 3), (64, 2)])
def test_msa_channel_major_fuse_matches_the_token_reference(dim, heads):
    # fuse (batched 1x1-conv GEMMs on (C, H*W)) against fuse_reference (per-cell tokens):
    # same fused map, same gradients for the input and every parameter.
    torch.manual_seed(1)
    m = build_fusion(FusionConfig.of("msa", dim=dim, heads=heads), 24).double().train()
    x = torch.randn(2, 3, 24, H, W, dtype=torch.float64, requires_grad=True)
    mask = torch.rand(2, 3, H, W) > 0.4
    mask[:, 0] = True
    mask[1, 2] = False                                   # an absent (padding) agent
    g = torch.randn(2, dim, H, W, dtype=torch.float64)
    res = []
    for fuse in (m.fuse, m.fuse_reference):
        x.grad = None
        m.zero_grad()
        y = fuse(x, mask)
        (y * g).sum().backward()
        grads = {k: p.grad.clone() for k, p in m.named_parameters()}
        res.append((y.detach(), x.grad.clone(), grads))
    (ya, xa, pa), (yb, xb, pb) = res
    assert ya.shape == (2, dim, H, W) and torch.allclose(ya, yb, rtol=1e-10, atol=1e-12)
    assert torch.allclose(xa, xb, rtol=1e-10, atol=1e-12)
    for k in pa:
        assert torch.allclose(pa[k], pb[k], rtol=1e-9, atol=1e-10), k


# -- registry: one config dataclass per method, read by config.py ----------------------------
def test_every_method_brings_its_own_config_and_aliases_resolve():
    from v2x_ahd_ros.model.fusion import fusion_aliases, fusion_class, fusion_config_class
    from v2x_ahd_ros.model.fusion.msa import MSAConfig

    assert fusion_config_class("msa") is MSAConfig
    assert fusion_class("fcooper") is fusion_class("max")
    assert fusion_aliases()["fcooper"] == "max" and "fcooper" not in available_fusions()
    assert FusionConfig(method="fcooper").params == FusionConfig(method="max").params
    for name in available_fusions():
        cls = fusion_config_class(name)
        assert dataclasses.is_dataclass(cls) and cls.__dataclass_params__.frozen, name
        cfg = FusionConfig(method=name)                        # defaults usable
        assert isinstance(cfg.params, cls)
        assert FusionConfig.from_flat(cfg.to_flat()) == cfg    # flat YAML round trip
    with pytest.raises(ConfigError, match="fusion.method.*'nope'.*msa.*aliases: fcooper = max"):
        fusion_config_class("nope")


def test_unknown_key_names_the_method_and_its_keys():
    with pytest.raises(ConfigError) as e:
        FusionConfig.from_flat({"method": "max", "dim": 64})
    msg = str(e.value)
    assert "fusion.dim" in msg and "'max'" in msg and "method" in msg
    with pytest.raises(ConfigError) as e:
        FusionConfig.of("msa", hedas=3)
    msg = str(e.value)
    assert "fusion.hedas" in msg and "'msa'" in msg and "dim, head_dim, heads" in msg
    with pytest.raises(ConfigError, match="params: fusion method 'max' takes a NoParams"):
        FusionConfig(method="max", params=FusionConfig.of("msa").params)


def test_dead_keys_are_dropped_with_a_warning():
    with pytest.warns(UserWarning, match="fusion.comm_range, fusion.max_agents: no longer"):
        cfg = FusionConfig.from_flat({"method": "msa", "dim": 32, "comm_range": 70.0,
                                      "max_agents": 5})
    assert cfg == FusionConfig.of("msa", dim=32) and "comm_range" not in cfg.to_flat()


# -- the hooks: agent_select on the agent side, auxiliary losses in training -----------------
@pytest.fixture()
def hooked_method():
    """A registered method with both optional hooks (removed from the registry afterwards)."""
    from v2x_ahd_ros.model.fusion import _REGISTRY, FusionOutput, register_fusion
    from v2x_ahd_ros.model.fusion.base import FusionBase

    @dataclasses.dataclass(frozen=True)
    class HookConfig:
        keep_x_above: float = 0.0

    @register_fusion("test_hooks", config=HookConfig)
    class HookFusion(FusionBase):
        def __init__(self, in_channels, cfg):
            super().__init__(in_channels, cfg)
            self.scale = torch.nn.Parameter(torch.ones(()))

        def agent_select(self, feature):
            shared = torch.zeros_like(feature[:, :1], dtype=torch.bool)
            shared[..., feature.shape[-1] // 2:] = True          # the front half only
            return shared

        def forward(self, inp):
            x, mask = self.warp_and_regroup(inp)
            fused = self.scale * x.amax(dim=1)
            return FusionOutput(fused, {"types": inp.agent_types.float().mean() * 0 + 0.5})

    yield "test_hooks"
    _REGISTRY.pop("test_hooks")


def test_agent_select_and_aux_losses_reach_the_model(hooked_method):
    from v2x_ahd_ros.data.dataset import collate
    from v2x_ahd_ros.model.detector import V2XAHD
    from v2x_ahd_ros.model.stages import run_stages
    from v2x_ahd_ros.runtime.testing import tiny_config

    cfg = dataclasses.replace(tiny_config(), fusion=FusionConfig(method=hooked_method))
    torch.manual_seed(0)
    model = V2XAHD(cfg)
    assert model.shares_selectively and not model.splits_warp
    names = [s.name for s in model.agent_stages(1)]
    assert names == ["pillars", "encoder", "compress", "select"]
    assert [s.name for s in model.ego_stages()] == ["decode", "fuse", "head", "postprocess"]
    g = cfg.grid
    pts = torch.tensor([[0.0, x, 0.0, -1.0, 0.5] for x in np.linspace(g.x_range[0] + 1,
                                                                       g.x_range[1] - 1, 40)],
                       dtype=torch.float32)
    model.eval()
    with torch.no_grad():
        st = run_stages(model.agent_stages(1), pts)
    w = st.wire.shape[-1]
    assert st.shared is not None and bool(st.shared[..., w // 2:].all())
    assert float(st.wire[..., : w // 2].abs().sum()) == 0          # unshared cells are zero
    from test_model_detector import random_sample

    model.train()
    rng = np.random.default_rng(0)
    out = model(collate([random_sample(rng, 2, (8, 4))]))
    assert float(out.losses["fusion_types"]) == pytest.approx(0.5)
    base = cfg.loss.lambda_det * out.losses["det"] + cfg.loss.lambda_kd * out.losses["kd"]
    assert float(out.total.detach()) == pytest.approx(float(base.detach()) + 0.5, rel=1e-6)
