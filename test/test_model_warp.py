"""Pose warp: a feature at a point of the agent's frame lands where that point falls in the ego
frame (within one cell), on a non-square grid, for rotations and translations."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from v2x_ahd_ros.config import GridSpec
from v2x_ahd_ros.model.warp import affine_theta, warp_to_ego, warp_to_ego_reference

GRID = GridSpec(x_range=(-25.6, 25.6), y_range=(-12.8, 12.8), voxel=(0.4, 0.4))   # 128 x 64
STRIDE = 2


def se2(x: float, y: float, yaw: float) -> torch.Tensor:
    T = torch.eye(4, dtype=torch.float64)
    c, s = math.cos(yaw), math.sin(yaw)
    T[:2, :2] = torch.tensor([[c, -s], [s, c]])
    T[0, 3], T[1, 3] = x, y
    return T


def cell_center(grid: GridSpec, stride: int, row: int, col: int) -> tuple[float, float]:
    return (grid.x_range[0] + (col + 0.5) * grid.voxel[0] * stride,
            grid.y_range[0] + (row + 0.5) * grid.voxel[1] * stride)


def cell_of(grid: GridSpec, stride: int, x: float, y: float) -> tuple[int, int]:
    return (int(math.floor((y - grid.y_range[0]) / (grid.voxel[1] * stride))),
            int(math.floor((x - grid.x_range[0]) / (grid.voxel[0] * stride))))


@pytest.mark.parametrize("pose", [
    (0.0, 0.0, 0.0), (5.0, 0.0, 0.0), (-3.2, 4.4, 0.0), (0.0, 0.0, math.pi / 2),
    (0.0, 0.0, 0.6), (6.0, -2.0, -1.1), (-4.0, 3.0, 2.5), (2.0, 1.0, math.pi),
])
def test_impulse_lands_where_the_point_falls(pose):
    h, w = GRID.feature_shape(STRIDE)
    T = se2(*pose)
    rng = np.random.default_rng(7)
    hits = 0
    for _ in range(12):
        # A blob of 3x3 cells so bilinear sampling keeps a clear maximum after rotation.
        r, c = int(rng.integers(4, h - 4)), int(rng.integers(4, w - 4))
        feat = torch.zeros(1, 1, h, w)
        feat[0, 0, r - 1:r + 2, c - 1:c + 2] = 0.5
        feat[0, 0, r, c] = 1.0
        x, y = cell_center(GRID, STRIDE, r, c)
        pe = T @ torch.tensor([x, y, 0.0, 1.0], dtype=torch.float64)
        er, ec = cell_of(GRID, STRIDE, float(pe[0]), float(pe[1]))
        warped, inside = warp_to_ego(feat, T[None].float(), GRID)
        if not (1 <= er < h - 1 and 1 <= ec < w - 1):
            continue                                        # the point leaves the ego grid
        hits += 1
        flat = int(warped[0, 0].argmax())
        wr, wc = divmod(flat, w)
        assert abs(wr - er) <= 1 and abs(wc - ec) <= 1, (pose, (r, c), (er, ec), (wr, wc))
        assert bool(inside[0, 0, er, ec])
    assert hits >= 4


def test_identity_is_exact_and_outside_is_zero():
    h, w = GRID.feature_shape(STRIDE)
    feat = torch.rand(2, 3, h, w)
    T = torch.stack([torch.eye(4), se2(200.0, 0.0, 0.3).float()])   # second agent far away
    warped, inside = warp_to_ego(feat, T, GRID)
    assert torch.equal(warped[0], feat[0]) and bool(inside[0].all())
    assert float(warped[1].abs().max()) == 0.0 and not bool(inside[1].any())


def test_half_shift_mask_covers_the_overlap_only():
    h, w = GRID.feature_shape(STRIDE)
    width = GRID.x_range[1] - GRID.x_range[0]
    T = se2(width / 2, 0.0, 0.0)[None].float()        # agent half a grid ahead of the ego
    warped, inside = warp_to_ego(torch.ones(1, 1, h, w), T, GRID)
    cols = inside[0, 0].any(dim=0)
    assert bool(cols[w // 2 + 1:].all()) and not bool(cols[: w // 2 - 1].any())
    assert torch.allclose(warped[0, 0][:, w // 2 + 1:], torch.ones(h, w // 2 - 1))


def test_theta_uses_both_extents():
    # On a 2:1 grid a 90 deg turn must scale the off-diagonal terms by the aspect ratio.
    th = affine_theta(se2(0, 0, math.pi / 2)[None], GRID)[0]
    assert th[0, 1].item() == pytest.approx(0.5) and th[1, 0].item() == pytest.approx(-2.0)


@pytest.mark.parametrize("poses", [
    [None, (3.0, -1.0, 0.4), None, (-5.0, 2.0, 2.0)],    # egos and others mixed
    [(3.0, -1.0, 0.4), (0.4, 0.2, -0.1)],                # nothing to skip
    [None, None],                                        # only egos: no resampling at all
])
def test_identity_skip_matches_the_full_warp_with_gradients(poses):
    # warp_to_ego resamples only the non-identity rows; the reference resamples every row and
    # puts the identity ones back: the same values, mask and input gradient.
    h, w = GRID.feature_shape(STRIDE)
    T = torch.stack([torch.eye(4) if p is None else se2(*p).float() for p in poses])
    feat = torch.rand(len(poses), 5, h, w, dtype=torch.float64, requires_grad=True)
    g = torch.randn(len(poses), 5, h, w, dtype=torch.float64)
    outs = []
    for fn in (warp_to_ego, warp_to_ego_reference):
        feat.grad = None
        warped, inside = fn(feat, T, GRID)
        (warped * g).sum().backward()
        outs.append((warped.detach(), inside, feat.grad.clone()))
    (wa, ia, ga), (wb, ib, gb) = outs
    assert torch.equal(ia, ib)
    assert torch.allclose(wa, wb, rtol=0, atol=1e-12) and torch.allclose(ga, gb, rtol=0, atol=1e-12)
    for i, p in enumerate(poses):
        if p is None:
            assert torch.equal(wa[i], feat[i].detach()) and torch.equal(ga[i], g[i])
