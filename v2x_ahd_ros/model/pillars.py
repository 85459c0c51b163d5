"""Pillarization, the PointPillars pillar feature net, and the scatter to the BEV grid.

Everything is vectorized (sort + unique_consecutive + ranks; no loops over points or pillars)
and deterministic: the same points in any order give the same pillars and the same kept points
up to the order of the input rows (within a pillar the first ``max_points_per_pillar`` points in
input order are kept, after a stable sort by pillar key).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

from v2x_ahd_ros.config import GridSpec, PillarConfig
from v2x_ahd_ros.model.sparse_conv import autocast_inputs

PFN_IN_CHANNELS = 10  # x, y, z, intensity, offsets to the pillar mean (3) and centre (3)

# Knuth's multiplicative hash; odd, so a bijection on 32-bit keys (no ties between pillars)
_HASH_MULT = 2654435761
_HASH_MOD = 1 << 32


@dataclass
class Pillars:
    """Pillars of a batch.

    coords: (P, 3) int64 [b, y, x], sorted by (b, y, x); unique.
    points: (K, 4) float x, y, z, intensity of the kept points, grouped by pillar (sorted).
    point_pillar: (K,) int64 pillar row of each kept point (non-decreasing).
    num_points: (P,) int64 kept points per pillar (1..max_points_per_pillar).
    """

    coords: Tensor
    points: Tensor
    point_pillar: Tensor
    num_points: Tensor
    batch_size: int
    shape_hw: tuple[int, int]

    @property
    def num_pillars(self) -> int:
        return int(self.coords.shape[0])


def _check_points(points: Tensor, batch_size: int) -> None:
    if not isinstance(points, Tensor) or points.dim() != 2 or points.shape[1] != 5:
        shape = tuple(points.shape) if isinstance(points, Tensor) else type(points).__name__
        raise ValueError(
            f"pillarize: points must be a (N, 5) tensor [sample, x, y, z, intensity], got {shape}"
        )
    if not points.is_floating_point():
        raise ValueError(f"pillarize: points must be floating point, got {points.dtype}")
    if batch_size < 1:
        raise ValueError(f"pillarize: batch_size must be >= 1, got {batch_size}")
    if points.shape[0]:
        b = points[:, 0]
        bad = (b != b.round()) | (b < 0) | (b > batch_size - 1) | ~torch.isfinite(b)
        if bool(bad.any()):
            first = int(bad.nonzero()[0, 0])
            raise ValueError(
                f"pillarize: points[{first}, 0] = {float(b[first])} is not a sample index in "
                f"0..{batch_size - 1} ({int(bad.sum())} bad rows)"
            )


@torch.no_grad()
def pillarize(points: Tensor, batch_size: int, grid: GridSpec, cfg: PillarConfig) -> Pillars:
    """Group (N, 5) [sample, x, y, z, intensity] points into pillars of ``grid``.

    Points outside the grid's x/y/z range (or non-finite) are dropped. Per pillar at most
    ``cfg.max_points_per_pillar`` points are kept (the first in input order). Per sample at
    most ``cfg.max_pillars`` pillars are kept; when a sample has more, the kept ones are those
    with the smallest hash of their cell key - deterministic, independent of the input order
    and spatially uniform (no bias towards low rows or dense cells).
    """
    _check_points(points, batch_size)
    dev = points.device
    ny, nx = grid.ny, grid.nx
    if batch_size * ny * nx >= _HASH_MOD:
        raise ValueError(f"pillarize: {batch_size} x {ny} x {nx} cells exceed the 32-bit key range")
    (x0, x1), (y0, y1), (z0, z1) = grid.x_range, grid.y_range, grid.z_range
    x, y, z = points[:, 1], points[:, 2], points[:, 3]
    inside = (x >= x0) & (x < x1) & (y >= y0) & (y < y1) & (z >= z0) & (z < z1)
    inside &= torch.isfinite(points[:, 4])
    n_inside = int(inside.sum())
    # Keys of every point, those outside the grid set to one past the last cell so that the
    # stable sort puts them last: no gather of the inside points before the sort. The sort
    # runs on the narrowest integer type that holds the keys (int16 sorts ~5x faster than
    # int64 on CPU; one sample of a 256 x 128 grid fits); the order is the same.
    cells = batch_size * ny * nx
    # clamp: float rounding just below the upper bound may give index n (NaN: outside anyway)
    ix = torch.floor((x - x0) / grid.voxel[0]).nan_to_num_(0.0).clamp_(0, nx - 1).long()
    iy = torch.floor((y - y0) / grid.voxel[1]).nan_to_num_(0.0).clamp_(0, ny - 1).long()
    b = points[:, 0].long()
    key = torch.where(inside, (b * ny + iy) * nx + ix, cells)
    sort_dtype = torch.int16 if cells < 2**15 else torch.int32 if cells < 2**31 else torch.int64
    key_sorted, order = torch.sort(key.to(sort_dtype), stable=True)
    key_sorted, order = key_sorted[:n_inside].long(), order[:n_inside]
    pkeys, inverse, counts = torch.unique_consecutive(
        key_sorted, return_inverse=True, return_counts=True
    )
    starts = torch.cumsum(counts, 0) - counts
    rank = torch.arange(key_sorted.shape[0], device=dev) - starts[inverse]
    keep_pt = rank < cfg.max_points_per_pillar

    plane = ny * nx
    pb = pkeys // plane
    per_sample = torch.bincount(pb, minlength=batch_size)
    if pkeys.numel() and int(per_sample.max()) > cfg.max_pillars:
        h = (pkeys * _HASH_MULT) % _HASH_MOD
        by_sample_hash = torch.argsort(pb * _HASH_MOD + h)
        sample_start = torch.cumsum(per_sample, 0) - per_sample
        rank_p = torch.arange(pkeys.shape[0], device=dev) - sample_start[pb[by_sample_hash]]
        keep_pillar = torch.zeros_like(pkeys, dtype=torch.bool)
        keep_pillar[by_sample_hash[rank_p < cfg.max_pillars]] = True
        new_row = torch.cumsum(keep_pillar, 0) - 1
        keep_pt &= keep_pillar[inverse]
        inverse = new_row[inverse]
        pkeys, counts = pkeys[keep_pillar], counts[keep_pillar]

    coords = torch.stack((pkeys // plane, (pkeys % plane) // nx, pkeys % nx), dim=1)
    return Pillars(
        coords=coords,
        points=points.index_select(0, order[keep_pt])[:, 1:5],   # whole rows: ~3x faster
        point_pillar=inverse[keep_pt],
        num_points=counts.clamp(max=cfg.max_points_per_pillar),
        batch_size=batch_size,
        shape_hw=(ny, nx),
    )


class _PillarMax(torch.autograd.Function):
    """Max over each pillar's points of (K, C) values -> (P, C). ``scatter_reduce`` amax is fast
    forward, but its autograd backward is ~10x slower than this winner-mask one. Exact ties
    (only duplicate points) each receive the full gradient."""

    @staticmethod
    def forward(ctx: Any, h: Tensor, idx: Tensor, num_pillars: int) -> Tensor:
        out = h.new_zeros(num_pillars, h.shape[1])
        out.scatter_reduce_(0, idx[:, None].expand_as(h), h, "amax", include_self=False)
        ctx.save_for_backward(h, idx, out)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor, None, None]:
        h, idx, out = ctx.saved_tensors
        g = grad.index_select(0, idx)
        return g.masked_fill_(h != out.index_select(0, idx), 0), None, None


class _LinearPillarMax(torch.autograd.Function):
    """max over each pillar's points of ``f @ w.T``: (K, Cin), (C, Cin) -> (P, C).

    Fused so that the only (K, C) tensor is the linear output, and the weight gradient is
    computed as ``f.T @ g`` (autograd's ``g.T @ f`` is ~9x slower for K >> C on this CPU).
    """

    @staticmethod
    def forward(ctx: Any, f: Tensor, w: Tensor, idx: Tensor, num_pillars: int) -> Tensor:
        z = torch.mm(f, w.t())
        out = z.new_zeros(num_pillars, z.shape[1])
        out.scatter_reduce_(0, idx[:, None].expand_as(z), z, "amax", include_self=False)
        ctx.save_for_backward(f, w, z, idx, out)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, Tensor, None, None]:
        f, w, z, idx, out = ctx.saved_tensors
        g = grad.index_select(0, idx)
        g.masked_fill_(z != out.index_select(0, idx), 0)
        gf = torch.mm(g, w) if ctx.needs_input_grad[0] else None
        return gf, torch.mm(f.t(), g).t(), None, None


class PillarFeatureNet(nn.Module):
    """PointPillars PFN: per point (x, y, z, i, offsets to the pillar mean and centre) ->
    Linear + BN + ReLU -> max over the pillar's kept points (padding never enters).

    Computed exactly but cheaply: BN statistics of the linear output follow from the mean and
    covariance of the 10 input features, BN's per-channel scale folds into the weight (so its
    sign does not matter), and as adding the shift and ReLU are monotone the max over points is
    taken before them. So only one (points x C) tensor is ever made, several times faster than
    the plain layer chain ``forward_reference`` (which the tests compare against)."""

    def __init__(self, grid: GridSpec, out_channels: int = 64) -> None:
        super().__init__()
        self.grid = grid
        self.out_channels = out_channels
        self.linear = nn.Linear(PFN_IN_CHANNELS, out_channels, bias=False)
        self.norm = nn.BatchNorm1d(out_channels, eps=1e-3)

    def point_features(self, p: Pillars) -> Tensor:
        """(K, 10) decorated point features."""
        g = self.grid
        xyz = p.points[:, :3]
        idx = p.point_pillar
        sums = xyz.new_zeros(p.num_pillars, 3).index_add_(0, idx, xyz)
        mean = sums / p.num_points.to(xyz.dtype).clamp(min=1)[:, None]
        centre = torch.stack(
            (
                (p.coords[:, 2].to(xyz.dtype) + 0.5) * g.voxel[0] + g.x_range[0],
                (p.coords[:, 1].to(xyz.dtype) + 0.5) * g.voxel[1] + g.y_range[0],
                xyz.new_full((p.num_pillars,), 0.5 * (g.z_range[0] + g.z_range[1])),
            ),
            dim=1,
        )
        return torch.cat((p.points, xyz - mean[idx], xyz - centre[idx]), dim=1)

    def forward(self, p: Pillars) -> Tensor:
        """(P, out_channels) pillar features, rows aligned with ``p.coords``."""
        if not self.training and not torch.is_grad_enabled():
            return self._forward_inference(p)
        w, bn = self.linear.weight, self.norm
        f = self.point_features(p).to(w.dtype)  # float64 points are fine
        k = f.shape[0]
        if self.training and k >= 2:
            mu_f = f.mean(0)
            fc = f - mu_f
            cov = fc.t() @ fc / k
            mu = w @ mu_f
            var = ((w @ cov) * w).sum(1).clamp(min=0)  # biased, as BN normalizes with
            if bn.track_running_stats and bn.running_mean is not None:
                with torch.no_grad():
                    m = bn.momentum if bn.momentum is not None else 0.1
                    bn.running_mean.mul_(1 - m).add_(mu.detach(), alpha=m)
                    bn.running_var.mul_(1 - m).add_(var.detach() * (k / (k - 1)), alpha=m)
                    bn.num_batches_tracked += 1
        else:  # eval, or too few points for batch statistics
            mu, var = bn.running_mean, bn.running_var
        scale = bn.weight * torch.rsqrt(var + bn.eps)
        shift = bn.bias - scale * mu
        f, w_scaled = autocast_inputs(f, w * scale[:, None])
        with torch.autocast(f.device.type, enabled=False):
            zmax = _LinearPillarMax.apply(f, w_scaled, p.point_pillar, p.num_pillars)
        return torch.relu(zmax + shift)

    def _forward_inference(self, p: Pillars) -> Tensor:
        """Eval without autograd: the same function without the (K, 10) decorated features.
        The two offset terms of the linear layer, ``(xyz - mean) @ W2`` and ``(xyz - centre)
        @ W3``, are ``xyz @ (W2 + W3)`` minus a constant per pillar, and a constant per pillar
        passes through the max: so the max runs over ``points @ W'`` (K x 4) and the pillar
        constants are added after it."""
        w, bn = self.linear.weight, self.norm
        scale = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
        shift = bn.bias - scale * bn.running_mean
        w = w * scale[:, None]                                  # (C, 10), BN folded in
        w_pt = w[:, :4].clone()
        w_pt[:, :3] += w[:, 4:7] + w[:, 7:10]                   # (C, 4) on x, y, z, intensity
        g = self.grid
        pts = p.points.to(w.dtype)
        idx = p.point_pillar
        xyz = pts[:, :3]
        mean = (xyz.new_zeros(p.num_pillars, 3).index_add_(0, idx, xyz)
                / p.num_points.to(xyz.dtype).clamp(min=1)[:, None])
        coords = p.coords.to(xyz.dtype)
        centre = torch.stack((
            (coords[:, 2] + 0.5) * g.voxel[0] + g.x_range[0],
            (coords[:, 1] + 0.5) * g.voxel[1] + g.y_range[0],
            xyz.new_full((p.num_pillars,), 0.5 * (g.z_range[0] + g.z_range[1]))), dim=1)
        z = torch.mm(pts, w_pt.t().contiguous())                # (K, C)
        zmax = z.new_zeros(p.num_pillars, z.shape[1])
        zmax.scatter_reduce_(0, idx[:, None].expand_as(z), z, "amax", include_self=False)
        per_pillar = shift - mean @ w[:, 4:7].t() - centre @ w[:, 7:10].t()
        return torch.relu(zmax + per_pillar)

    def forward_reference(self, p: Pillars) -> Tensor:
        """The plain Linear -> BN -> ReLU -> max chain (slow; for tests)."""
        h = torch.relu(self.norm(self.linear(self.point_features(p))))
        return _PillarMax.apply(h, p.point_pillar, p.num_pillars)


def scatter_to_bev(
    features: Tensor,
    coords: Tensor,
    batch_size: int,
    shape_hw: tuple[int, int],
    channels_last: bool = False,
) -> Tensor:
    """(P, C) pillar features at [b, y, x] -> (B, C, H, W) pseudo-image (zeros elsewhere)."""
    h, w = shape_hw
    c = features.shape[1]
    keys = (coords[:, 0] * h + coords[:, 1]) * w + coords[:, 2]
    flat = features.new_zeros(batch_size * h * w, c).index_copy(0, keys, features)
    dense = flat.view(batch_size, h, w, c).permute(0, 3, 1, 2)  # channels_last layout, no copy
    return dense if channels_last else dense.contiguous()


def occupancy_map(
    coords: Tensor, batch_size: int, shape_hw: tuple[int, int], stride: int, dtype: torch.dtype
) -> Tensor:
    """(B, 1, H/stride, W/stride) 0/1: any pillar inside each feature cell."""
    h, w = shape_hw[0] // stride, shape_hw[1] // stride
    occ = torch.zeros(batch_size, h, w, dtype=dtype, device=coords.device)
    occ[coords[:, 0], coords[:, 1] // stride, coords[:, 2] // stride] = 1
    return occ[:, None]
