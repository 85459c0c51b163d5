"""Pillarization (caps, range drop, determinism, BEV layout) and the pillar feature net."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from v2x_ahd_ros.config import GridSpec, PillarConfig
from v2x_ahd_ros.model.pillars import (
    PillarFeatureNet,
    _PillarMax,
    occupancy_map,
    pillarize,
    scatter_to_bev,
)

GRID = GridSpec(x_range=(-6.4, 6.4), y_range=(-3.2, 3.2), z_range=(-3.0, 1.0), voxel=(0.4, 0.4))


def cloud(n: int, batch_size: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    b = torch.randint(0, batch_size, (n, 1), generator=g).float()
    xyz = (torch.rand(n, 3, generator=g) - 0.5) * torch.tensor([14.0, 7.5, 4.4])
    xyz[:, 2] -= 1.0
    return torch.cat((b, xyz, torch.rand(n, 1, generator=g)), 1)


def test_bev_layout_rows_are_y_and_cols_are_x():
    pts = torch.tensor([
        [0, -6.3, -3.1, 0.0, 0.5],   # x_min, y_min corner -> row 0, col 0
        [0, 6.3, -2.9, 0.0, 0.5],    # x_max side, second row -> row 0 (y -2.9 in [-3.2, -2.8))
        [1, 6.3, 3.1, 0.0, 0.5],     # sample 1, top-right corner
        [1, -6.4, -3.2, -3.0, 0.5],  # exactly on the lower bounds: kept in cell (0, 0)
    ])
    p = pillarize(pts, 2, GRID, PillarConfig())
    assert p.coords.tolist() == [[0, 0, 0], [0, 0, GRID.nx - 1], [1, 0, 0],
                                 [1, GRID.ny - 1, GRID.nx - 1]]
    bev = scatter_to_bev(torch.arange(4.0)[:, None], p.coords, 2, GRID.shape_hw)
    assert bev.shape == (2, 1, GRID.ny, GRID.nx)
    assert bev[0, 0, 0, GRID.nx - 1] == 1 and bev[1, 0, GRID.ny - 1, GRID.nx - 1] == 3


def test_out_of_range_and_non_finite_points_are_dropped():
    pts = torch.tensor([
        [0, 0.0, 0.0, 0.0, 0.5],     # kept
        [0, 6.4, 0.0, 0.0, 0.5],     # x == x_max: outside (half-open range)
        [0, -6.5, 0.0, 0.0, 0.5],
        [0, 0.0, 3.3, 0.0, 0.5],
        [0, 0.0, 0.0, 1.0, 0.5],     # z == z_max
        [0, 0.0, 0.0, -3.01, 0.5],
        [0, float("nan"), 0.0, 0.0, 0.5],
        [0, 0.0, 0.0, 0.0, float("inf")],
    ])
    p = pillarize(pts, 1, GRID, PillarConfig())
    assert p.num_pillars == 1 and p.points.shape == (1, 4)
    assert p.points[0].tolist() == [0.0, 0.0, 0.0, 0.5]


def test_max_points_per_pillar_keeps_first_points_in_input_order():
    n = 40
    pts = torch.zeros(n + 1, 5)
    pts[:n, 1] = 0.1 + torch.arange(n) * 1e-3   # 40 points in one pillar, distinct x
    pts[:n, 4] = torch.arange(n) / n
    pts[n] = torch.tensor([0, 2.0, 1.0, 0.0, 0.9])  # another pillar with one point
    shuffled = torch.cat((pts[n:], pts[:n]))    # order within the big pillar unchanged
    p = pillarize(shuffled, 1, GRID, PillarConfig(max_points_per_pillar=32))
    assert p.num_points.tolist() == [32, 1]
    assert p.point_pillar.tolist() == [0] * 32 + [1]
    torch.testing.assert_close(p.points[:32], pts[:32, 1:])


def test_pillarization_is_deterministic_and_order_independent_below_caps():
    pts = cloud(3000, 3, seed=0)
    cfg = PillarConfig(max_points_per_pillar=1000)
    a = pillarize(pts, 3, GRID, cfg)
    b = pillarize(pts, 3, GRID, cfg)
    perm = torch.randperm(pts.shape[0], generator=torch.Generator().manual_seed(1))
    c = pillarize(pts[perm], 3, GRID, cfg)
    for q in (b, c):
        assert torch.equal(a.coords, q.coords)
        assert torch.equal(a.num_points, q.num_points)
        assert torch.equal(a.point_pillar, q.point_pillar)
    assert torch.equal(a.points, b.points)
    # same multiset of points per pillar (ordering within a pillar follows the input order)
    key_a = torch.sort(a.point_pillar.double() * 1e3 + a.points[:, 0].double()).values
    key_c = torch.sort(c.point_pillar.double() * 1e3 + c.points[:, 0].double()).values
    assert torch.equal(key_a, key_c)
    # the coordinates are sorted (b, y, x) and unique
    keys = (a.coords[:, 0] * GRID.ny + a.coords[:, 1]) * GRID.nx + a.coords[:, 2]
    assert bool((keys[1:] > keys[:-1]).all())


def test_max_pillars_is_per_sample_deterministic_and_order_independent():
    pts = cloud(4000, 2, seed=2)
    # sample 1 gets only a few points, so only sample 0 is capped
    pts = pts[(pts[:, 0] == 0) | (torch.arange(pts.shape[0]) < 200)]
    full = pillarize(pts, 2, GRID, PillarConfig())
    per_sample = torch.bincount(full.coords[:, 0], minlength=2)
    cap = int(per_sample[1]) + 10
    assert per_sample[0] > cap > per_sample[1]
    capped = pillarize(pts, 2, GRID, PillarConfig(max_pillars=cap))
    assert torch.bincount(capped.coords[:, 0], minlength=2).tolist() == [cap, per_sample[1]]
    perm = torch.randperm(pts.shape[0], generator=torch.Generator().manual_seed(3))
    again = pillarize(pts[perm], 2, GRID, PillarConfig(max_pillars=cap))
    assert torch.equal(capped.coords, again.coords)
    # kept pillars are a subset of all pillars, with their points and counts intact
    full_set = {tuple(r) for r in full.coords.tolist()}
    assert {tuple(r) for r in capped.coords.tolist()} <= full_set
    assert capped.points.shape[0] == int(capped.num_points.sum())
    assert torch.equal(torch.bincount(capped.point_pillar, minlength=capped.num_pillars),
                       capped.num_points)
    # kept points really lie in their pillar
    c = capped.coords[capped.point_pillar]
    ix = torch.floor((capped.points[:, 0] - GRID.x_range[0]) / 0.4).long()
    iy = torch.floor((capped.points[:, 1] - GRID.y_range[0]) / 0.4).long()
    assert torch.equal(ix, c[:, 2]) and torch.equal(iy, c[:, 1])


def test_bad_point_arrays_are_rejected():
    with pytest.raises(ValueError, match=r"\(N, 5\)"):
        pillarize(torch.zeros(4, 4), 1, GRID, PillarConfig())
    bad = cloud(10, 2, seed=4)
    bad[3, 0] = 2.0
    with pytest.raises(ValueError, match=r"points\[3, 0\] = 2.0 is not a sample index in 0..1"):
        pillarize(bad, 2, GRID, PillarConfig())
    bad[3, 0] = 0.5
    with pytest.raises(ValueError, match="not a sample index"):
        pillarize(bad, 2, GRID, PillarConfig())


def test_pfn_features_and_max_over_points():
    pts = torch.tensor([
        [0, 0.1, 0.1, 0.0, 0.2],
        [0, 0.3, 0.3, -1.0, 0.4],
        [0, 2.1, 1.1, 0.5, 0.6],  # a later pillar (higher row)
    ])
    p = pillarize(pts, 1, GRID, PillarConfig())
    pfn = PillarFeatureNet(GRID, 8).eval()
    f = pfn.point_features(p)
    assert f.shape == (3, 10)
    # offsets to the pillar mean: the two first points share a pillar with mean (0.2, 0.2, -0.5)
    torch.testing.assert_close(f[0, 4:7], torch.tensor([-0.1, -0.1, 0.5]))
    torch.testing.assert_close(f[2, 4:7], torch.zeros(3))
    # offsets to the pillar centre (0.2, 0.2, z-range middle -1.0) for the first pillar
    torch.testing.assert_close(f[1, 7:10], torch.tensor([0.1, 0.1, 0.0]), atol=1e-6, rtol=0)
    out = pfn(p)
    h = torch.relu(pfn.norm(pfn.linear(f)))
    torch.testing.assert_close(out, torch.stack((h[:2].amax(0), h[2])))


def test_pillar_max_gradient_matches_autograd_reference():
    g = torch.Generator().manual_seed(5)
    h = torch.randn(30, 4, dtype=torch.float64, generator=g, requires_grad=True)
    idx = torch.sort(torch.randint(0, 7, (30,), generator=g)).values
    idx[:7] = torch.arange(7)  # every pillar has a point
    idx = torch.sort(idx).values
    assert torch.autograd.gradcheck(lambda t: _PillarMax.apply(t, idx, 7), (h,))
    out = _PillarMax.apply(h, idx, 7)
    ref = h.new_zeros(7, 4).scatter_reduce(0, idx[:, None].expand(-1, 4), h, "amax",
                                           include_self=False)
    torch.testing.assert_close(out, ref)


def test_pfn_trains_with_empty_and_single_pillar_inputs():
    pfn = PillarFeatureNet(GRID, 8).train()
    for n in (0, 1):
        p = pillarize(cloud(n, 1, seed=6), 1, GRID, PillarConfig())
        out = pfn(p)
        assert out.shape == (p.num_pillars, 8)


def test_occupancy_map_at_stride():
    coords = torch.tensor([[0, 0, 0], [0, 5, 9], [1, 15, 31]])
    occ = occupancy_map(coords, 2, GRID.shape_hw, 4, torch.float32)
    assert occ.shape == (2, 1, 4, 8)
    expected = np.zeros((2, 4, 8))
    expected[0, 0, 0] = expected[0, 1, 2] = expected[1, 3, 7] = 1
    assert np.array_equal(occ[:, 0].numpy(), expected)


@pytest.mark.parametrize("train", [True, False])
def test_fused_pfn_equals_plain_linear_bn_relu_max(train):
    pts = cloud(4000, 2, seed=7)
    p = pillarize(pts, 2, GRID, PillarConfig(max_points_per_pillar=8))
    torch.manual_seed(0)
    fused = PillarFeatureNet(GRID, 16)
    with torch.no_grad():  # non-trivial BN parameters, one negative scale
        fused.norm.weight.uniform_(0.5, 1.5)
        fused.norm.weight[3] = -0.7
        fused.norm.bias.uniform_(-0.2, 0.2)
        fused.norm.running_mean.uniform_(-1, 1)
        fused.norm.running_var.uniform_(0.5, 2)
    ref = PillarFeatureNet(GRID, 16)
    ref.load_state_dict(fused.state_dict())
    fused.train(train)
    ref.train(train)
    out, out_ref = fused(p), ref.forward_reference(p)
    torch.testing.assert_close(out, out_ref, atol=1e-4, rtol=1e-4)
    g = torch.randn(out.shape, generator=torch.Generator().manual_seed(8))
    out.backward(g)
    out_ref.backward(g)
    for (name, a), b in zip(fused.named_parameters(), ref.parameters(), strict=True):
        torch.testing.assert_close(a.grad, b.grad, atol=1e-3, rtol=1e-3, msg=name)
    for name, a in fused.named_buffers():  # running statistics updated identically
        torch.testing.assert_close(a, dict(ref.named_buffers())[name], atol=1e-4, rtol=1e-4,
                                   msg=name)


def test_inference_pfn_equals_plain_chain():
    # eval without autograd takes the per-pillar-constant form (no (K, 10) features)
    pts = cloud(6000, 2, seed=9)
    p = pillarize(pts, 2, GRID, PillarConfig(max_points_per_pillar=8))
    torch.manual_seed(1)
    pfn = PillarFeatureNet(GRID, 16).eval()
    with torch.no_grad():
        pfn.norm.weight.uniform_(0.5, 1.5)
        pfn.norm.weight[5] = -0.9
        pfn.norm.bias.uniform_(-0.2, 0.2)
        pfn.norm.running_mean.uniform_(-1, 1)
        pfn.norm.running_var.uniform_(0.5, 2)
    ref = pfn.forward_reference(p)
    with torch.no_grad():
        fast = pfn(p)
    assert ref.requires_grad and not fast.requires_grad
    torch.testing.assert_close(fast, ref.detach(), atol=1e-4, rtol=1e-4)
    empty = pillarize(pts[:0], 2, GRID, PillarConfig())
    with torch.no_grad():
        assert pfn(empty).shape == (0, 16)
