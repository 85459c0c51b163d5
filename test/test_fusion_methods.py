"""Every registered fusion method: one contract test over ``available_fusions()`` (shapes,
gradients, masking of absent and out-of-view agents, ego-only input, permutation of the non-ego
agents), 1 to 5 agents, and each new method's own behaviour (att, v2vnet, disconet, v2xvit,
where2comm)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from v2x_ahd_ros.config import FusionConfig, GridSpec
from v2x_ahd_ros.model.fusion import FusionInput, available_fusions, build_fusion, fused_map

GRID = GridSpec(x_range=(-12.8, 12.8), y_range=(-6.4, 6.4), voxel=(0.4, 0.4))   # 64 x 32
STRIDE = 2
H, W = GRID.feature_shape(STRIDE)     # 16 x 32
C = 24
# Small settings per method so that every case is a few milliseconds.
SMALL = {"msa": {"dim": 16, "heads": 2}, "v2vnet": {"hidden": 16}, "disconet": {"hidden": 8},
         "v2xvit": {"dim": 16, "heads": 2, "windows": [4, 8]}}
# Methods whose output is a set function of the non-ego agents (the new ones say so themselves).
SET_FUNCTIONS = {"max", "msa"}
UNREAD = {("v2xvit", "hmsa.0.out.1.weight"), ("v2xvit", "hmsa.0.out.1.bias")}


def se2(x: float, y: float, yaw: float) -> torch.Tensor:
    T = torch.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    T[:2, :2] = torch.tensor([[c, -s], [s, c]])
    T[0, 3], T[1, 3] = x, y
    return T


def make(name: str, seed: int = 0) -> torch.nn.Module:
    torch.manual_seed(seed)
    return build_fusion(FusionConfig.of(name, **SMALL.get(name, {})), C)


def run(m, feats, record_len, T, types=None, delay=None) -> torch.Tensor:
    out = m(FusionInput.build(feats, torch.as_tensor(record_len), T, GRID, STRIDE, types, delay))
    return fused_map(out)[0]


def poses(n: int, seed: int = 0) -> torch.Tensor:
    """Ego identity, then n-1 agents a few metres away (overlapping views)."""
    rng = np.random.default_rng(seed)
    return torch.stack([torch.eye(4)] + [se2(*rng.uniform(-3, 3, 2), rng.uniform(-0.6, 0.6))
                                         for _ in range(n - 1)])


def claims_permutation(m: torch.nn.Module, name: str) -> bool:
    return name in SET_FUNCTIONS or bool(getattr(m, "permutation_invariant", False))


METHODS = available_fusions()


def test_registry_has_every_method_of_the_paper():
    assert {"att", "disconet", "max", "msa", "v2vnet", "v2xvit", "where2comm"} <= set(METHODS)


@pytest.mark.parametrize("name", METHODS)
@pytest.mark.parametrize("n_agents", [1, 2, 3, 4, 5])
def test_contract_forward_backward_with_padding(name, n_agents):
    """Sample 0 has n agents, sample 1 only its ego (padded inside): right shape, finite,
    gradients reach the inputs of every agent and every parameter."""
    m = make(name).train()
    torch.manual_seed(n_agents)
    feats = torch.randn(n_agents + 1, C, H, W).relu().requires_grad_(True)
    T = torch.cat([poses(n_agents, n_agents), torch.eye(4)[None]])
    types = torch.tensor([i % 2 for i in range(n_agents)] + [0])   # vehicles and RSUs
    out = run(m, feats, [n_agents, 1], T, types)
    assert out.shape == (2, m.out_channels, H, W) and bool(torch.isfinite(out).all())
    out.square().mean().backward()
    assert feats.grad is not None and bool(torch.isfinite(feats.grad).all())
    for i in range(n_agents + 1):     # every present agent influences its ego's map
        assert float(feats.grad[i].abs().sum()) > 0, (name, i)
    for pname, p in m.named_parameters():
        assert p.grad is not None and bool(torch.isfinite(p.grad).all()), (name, pname)
        # Weights of the agent interaction only learn when there is a peer; with one V2X-ViT
        # layer the non-ego tokens' type-1 output projection is never read by the ego.
        if n_agents >= 2 and (name, pname) not in UNREAD:
            assert float(p.grad.abs().sum()) > 0, (name, pname)


@pytest.mark.parametrize("name", METHODS)
def test_contract_ego_only_absent_and_out_of_view_agents(name):
    """An ego alone gives a finite map; agents out of view (500 m away) and the padding of a
    smaller sample in the same batch change nothing."""
    m = make(name).eval()
    torch.manual_seed(1)
    ego_a, far1, far2, ego_b = torch.randn(4, C, H, W).relu().unbind(0)
    with torch.no_grad():
        alone_a = run(m, ego_a[None], [1], torch.eye(4)[None])
        alone_b = run(m, ego_b[None], [1], torch.eye(4)[None])
        assert bool(torch.isfinite(alone_a).all())
        T = torch.stack([torch.eye(4), se2(500.0, 0.0, 0.0), se2(0.0, -400.0, 1.0), torch.eye(4)])
        out = run(m, torch.stack([ego_a, far1, far2, ego_b]), [3, 1], T,
                  types=torch.tensor([0, 1, 0, 0]), delay=torch.tensor([0.0, 0.1, 0.2, 0.0]))
    assert torch.allclose(out[0], alone_a[0], atol=1e-5), name
    assert torch.allclose(out[1], alone_b[0], atol=1e-5), name


@pytest.mark.parametrize("name", METHODS)
def test_contract_overlap_changes_only_the_overlapping_cells(name):
    """An agent whose grid covers the front half changes the fused map there and, for the
    methods without spatial mixing, nowhere else."""
    m = make(name).eval()
    torch.manual_seed(2)
    ego, other = torch.randn(2, C, H, W).relu().unbind(0)
    width = GRID.x_range[1] - GRID.x_range[0]
    T = torch.stack([torch.eye(4), se2(width / 2, 0.0, 0.0)])
    with torch.no_grad():
        out = run(m, torch.stack([ego, other]), [2], T)[0]
        alone = run(m, ego[None], [1], torch.eye(4)[None])[0]
    same = torch.isclose(out, alone, atol=1e-5).all(dim=0)
    assert not bool(same[:, W // 2 + 2:].all()), name                 # front: fused
    if name in {"att", "disconet", "max", "msa", "where2comm"}:       # per-cell methods
        assert bool(same[:, : W // 2 - 1].all()), name


@pytest.mark.parametrize("name", METHODS)
def test_contract_permutation_of_non_ego_agents(name):
    m = make(name).eval()
    if not claims_permutation(m, name):
        pytest.fail(f"{name}: every method here is a set function of its peers; declare "
                    f"permutation_invariant = True or list why not")
    torch.manual_seed(4)
    feats = torch.randn(4, C, H, W).relu()
    T = poses(4, 7)
    types, delay = torch.tensor([0, 1, 0, 1]), torch.tensor([0.0, 0.1, 0.3, 0.2])
    perm = torch.tensor([0, 3, 1, 2])
    with torch.no_grad():
        a = run(m, feats, [4], T, types, delay)
        b = run(m, feats[perm], [4], T[perm], types[perm], delay[perm])
    assert torch.allclose(a, b, atol=1e-5), name


# -- method specifics --------------------------------------------------------------------------
def test_att_is_parameter_free_scaled_dot_product_at_the_ego():
    m = make("att")
    assert sum(p.numel() for p in m.parameters()) == 0 and m.out_channels == C
    a, b = torch.randn(2, C, H, W).unbind(0)
    out = run(m, torch.stack([a, b]), [2], torch.eye(4).repeat(2, 1, 1))[0]
    s = torch.stack([(a * a).sum(0), (a * b).sum(0)]) / math.sqrt(C)
    w = s.softmax(0)
    assert torch.allclose(out, w[0] * a + w[1] * b, atol=1e-5)


def test_v2vnet_rounds_and_pose_aware_messages():
    torch.manual_seed(0)
    one = build_fusion(FusionConfig.of("v2vnet", hidden=8, rounds=1), C).eval()
    three = build_fusion(FusionConfig.of("v2vnet", hidden=8, rounds=3), C).eval()
    three.load_state_dict(one.state_dict())            # same weights, more rounds
    assert one.out_channels == 8
    feats = torch.randn(3, C, H, W).relu()
    T = poses(3, 3)
    with torch.no_grad():
        assert not torch.allclose(run(one, feats, [3], T), run(three, feats, [3], T), atol=1e-4)
        # Moving agent 2 changes what the ego receives even through agent 1 (multi-hop).
        moved = T.clone()
        moved[2] = se2(2.0, -2.0, 0.4)
        assert not torch.allclose(run(three, feats, [3], T), run(three, feats, [3], moved))


def test_disconet_edge_weights_are_a_masked_softmax():
    m = make("disconet").eval()
    torch.manual_seed(0)
    feats = torch.randn(3, C, H, W).relu()
    T = torch.stack([torch.eye(4), se2(1.0, 0.5, 0.1), se2(500.0, 0.0, 0.0)])
    inp = FusionInput.build(feats, torch.tensor([3]), T, GRID, STRIDE)
    x, mask = m.warp_and_regroup(inp)
    with torch.no_grad():
        wts = m.edge_weights(x, mask)
    assert torch.allclose(wts.sum(1), torch.ones(1, H, W), atol=1e-6)
    assert float(wts[:, 2].abs().max()) == 0.0                        # out of view: weight 0
    assert bool((wts[:, 0] > 0).all())                                # the ego always counts


def test_v2xvit_reads_agent_types_and_delays():
    m = make("v2xvit").eval()
    with torch.no_grad():                               # make the type-specific weights differ
        m.hmsa[0].edge_b[0, 1] += 1.0
    torch.manual_seed(0)
    feats = torch.randn(2, C, H, W).relu()
    T = poses(2, 2)
    with torch.no_grad():
        base = run(m, feats, [2], T, torch.tensor([0, 0]), torch.tensor([0.0, 0.0]))
        rsu = run(m, feats, [2], T, torch.tensor([0, 1]), torch.tensor([0.0, 0.0]))
        late = run(m, feats, [2], T, torch.tensor([0, 0]), torch.tensor([0.0, 0.2]))
    assert not torch.allclose(base, rsu, atol=1e-4)
    assert not torch.allclose(base, late, atol=1e-4)
    with pytest.raises(ValueError, match="agent_types"):
        run(m, feats, [2], T, torch.tensor([0, 2]))
    with pytest.raises(ValueError, match="time_delay"):
        run(m, feats, [2], T, None, torch.tensor([0.0, float("nan")]))


def test_v2xvit_window_padding_when_the_map_is_not_a_multiple():
    m = build_fusion(FusionConfig.of("v2xvit", dim=8, heads=2, windows=[5, 7]), C).eval()
    with torch.no_grad():
        out = run(m, torch.randn(2, C, H, W), [2], poses(2, 1))
    assert out.shape == (1, 8, H, W) and bool(torch.isfinite(out).all())


def test_where2comm_threshold_budget_and_message_bytes():
    from v2x_ahd_ros.features import ENCODING_SPARSE_COO, FeatureSpec, encode_feature
    from v2x_ahd_ros.model.fusion.where2comm import sparse_message_bytes

    m = build_fusion(FusionConfig.of("where2comm", threshold=0.5, top_k_ratio=0.1), C)
    torch.manual_seed(0)
    with torch.no_grad():
        m.confidence.weight.normal_()
        m.confidence.bias.zero_()
    feat = torch.randn(2, C, H, W).relu()
    shared = m.agent_select(feat)
    sel = feat * shared
    conf = m.confidence_map(feat)
    assert shared.shape == (2, 1, H, W) and shared.dtype == torch.bool
    assert bool((conf[shared] > 0.5).all())                          # threshold holds
    assert int(shared[0].sum()) <= math.ceil(0.1 * H * W)            # budget holds
    # The codec's sparse payload is exactly what sparse_message_bytes says (fp16 wire).
    spec = FeatureSpec.from_grid((C, H, W), GRID, STRIDE, "m")
    fields = encode_feature(sel[0].numpy() + 1e-3 * shared[0].numpy(), spec, agent_id="a",
                            agent_type=0, stamp_ns=1, frame_id="a/lidar",
                            T_map_sensor=np.eye(4), sensor_height=1.8, sequence=0,
                            encoding=ENCODING_SPARSE_COO)
    assert len(fields["payload"]) == int(sparse_message_bytes(shared, C)[0])
    assert len(fields["payload"]) < spec.nbytes_dense / 5
    # No budget, threshold 0: everything is shared.
    full = build_fusion(FusionConfig.of("where2comm", threshold=0.0), C)
    assert bool(full.agent_select(feat).all())


def test_where2comm_ego_keeps_its_whole_map_collaborators_are_selected():
    """The paper's rule: only what the collaborators send is sparsified; the ego fuses its own
    map whole (training, the offline strategies and the staged model alike)."""
    import dataclasses

    from test_model_detector import random_sample, tiny_config

    from v2x_ahd_ros.data.dataset import collate
    from v2x_ahd_ros.model.detector import V2XAHD
    from v2x_ahd_ros.model.stages import run_stages
    from v2x_ahd_ros.strategy.intermediate import encode_batch

    cfg = tiny_config()
    cfg = dataclasses.replace(cfg, fusion=FusionConfig.of("where2comm", threshold=0.5))
    torch.manual_seed(0)
    model = V2XAHD(cfg).eval()
    with torch.no_grad():
        model.fusion.confidence.weight.normal_()          # some cells above 0.5, some below
        model.fusion.confidence.bias.zero_()
    rng = np.random.default_rng(0)
    batch = collate([random_sample(rng, 3, (10.0, 5.0)), random_sample(rng, 2, (10.0, 5.0))])
    rl = batch.record_len
    ego = model.ego_rows(rl)
    assert ego.tolist() == [True, False, False, True, False]
    n = int(rl.sum())
    with torch.no_grad():
        whole = run_stages(model.agent_stages(n)[:3], batch.points)     # before "select"
        st = run_stages(model.agent_stages(n, ego), batch.points)
        low = model.fusion.confidence_map(whole.feature) <= 0.5          # (n, 1, H, W)
    assert bool(low[~ego].any()) and bool(low[ego].any())
    assert torch.equal(st.wire[ego], whole.wire[ego])                   # the egos: untouched
    assert bool(st.shared[ego].all())
    others = st.wire[~ego]
    assert float(others[low[~ego].expand_as(others)].abs().max()) == 0.0   # low cells zeroed
    assert torch.equal(others[~low[~ego].expand_as(others)],
                       whole.wire[~ego][~low[~ego].expand_as(others)])
    # The offline strategy and training use the same rule.
    with torch.no_grad():
        assert torch.equal(encode_batch(model, batch.points, n, ego)[ego],
                           whole.wire[ego].half().float())
    # Live: an encoder sends the selected cells to the others and its whole map to its own ego
    # (on /<agent>/feature_own, which the ego's fusion node reads instead of /<agent>/feature).
    from v2x_ahd_ros.runtime.model_runner import ModelRunner
    from v2x_ahd_ros.strategy import get_strategy

    runner = ModelRunner(model.eval(), cfg, device="cpu")
    cloud = batch.points[batch.points[:, 0] == 1][:, 1:].numpy()
    shared, own_map = runner.encode_both(cloud, cfg.grid.ref_sensor_height)
    assert own_map is not None and np.array_equal(
        own_map, runner.encode(cloud, cfg.grid.ref_sensor_height, own=True))
    assert np.array_equal(shared, runner.encode(cloud, cfg.grid.ref_sensor_height))
    sent = shared != 0
    assert (own_map != 0).sum() > sent.sum() > 0 and np.array_equal(shared[sent], own_map[sent])
    assert get_strategy("intermediate").own_topic("cav_0", model) == "/cav_0/feature_own"
    assert get_strategy("none").own_topic("cav_0", model) is None      # it sends its whole map
    seen = []
    select = model._select

    def spy(st, own=None):
        out = select(st, own)
        seen.append((st.wire.detach(), out.wire.detach(), own))
        return out

    model._select = spy
    model.train().forward_train(batch)
    before, after, own = seen[-1]
    assert torch.equal(own, ego) and torch.equal(after[ego], before[ego])
    assert not torch.equal(after[~ego], before[~ego])
    plain = V2XAHD(tiny_config())
    assert get_strategy("intermediate").own_topic("cav_0", plain) is None
    assert ModelRunner(plain.eval(), plain.cfg, device="cpu").encode_both(
        cloud, cfg.grid.ref_sensor_height)[1] is None


@pytest.mark.parametrize("name", METHODS)
def test_every_method_trains_inside_the_detector(name):
    """One real training step of the staged detector with each method (tiny grid)."""
    import dataclasses

    from test_model_detector import random_sample, tiny_config

    from v2x_ahd_ros.data.dataset import collate
    from v2x_ahd_ros.model.detector import V2XAHD
    cfg = tiny_config()
    cfg = dataclasses.replace(cfg, fusion=FusionConfig.of(name, **SMALL.get(name, {})))
    torch.manual_seed(0)
    model = V2XAHD(cfg).train()
    rng = np.random.default_rng(0)
    batch = collate([random_sample(rng, 3, (10.0, 5.0)), random_sample(rng, 1, (10.0, 5.0))])
    out = model.forward_train(batch)
    assert math.isfinite(float(out.total.detach()))
    out.total.backward()
    assert model.shares_selectively == (name == "where2comm")
    grads = [p.grad for p in model.fusion.parameters()]
    assert all(g is not None and bool(torch.isfinite(g).all()) for g in grads), name
    model.eval()
    with torch.no_grad():
        wire = model.encode(batch.points, 4)
        dets = model.predict(model.decode_fuse_detect(wire, batch.record_len, batch.T_ego_agent))
    assert len(dets) == 2
