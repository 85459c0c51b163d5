"""Sparse 2D convolution on BEV pillar grids behind one interface.

Backends:
- ``torch``: pure-PyTorch rulebook implementation. For every kernel offset a list of
  (input row, output row) pairs is built from the active coordinates with a dense index-grid
  lookup; the convolution is then, per offset, gather -> matmul -> ``index_add_``. Runs on CPU and
  CUDA, needs no compiled code. Rulebooks are cached on the tensor's ``cache`` dict, which
  submanifold layers pass on unchanged, so all SubM layers of one stage share one rulebook.
  Without autograd (inference) the same convolution runs from a neighbour table instead: per
  output site the input row under each offset, so one gather of (sites, kh*kw*Cin) and one
  matmul replace the per-offset gathers, matmuls and scatters (same sums; 1.6x less time for
  compact_v2's student on a real sweep, ``bench/bench_encoder.py --inference-forms``).
- ``spconv``: optional adapter (CUDA only, imported lazily). spconv 2.3's CPU path is unusable
  (backward needs CUDA, its OpenMP scatter races; see shared/notes/compute.md), so it is never
  used on CPU. Written without a GPU or spconv to test it on, so the first call of each layer
  kind compares it with the torch backend: 'auto' falls back to torch (with a warning) if it
  fails or disagrees, an explicit 'spconv' raises.

Weights are always stored as dense ``Conv2d``-shaped tensors ``[Cout, Cin, kh, kw]`` with
``F.conv2d`` (cross-correlation) semantics, so checkpoints do not depend on the backend; the spconv
adapter permutes to its ``[Cout, kh, kw, Cin]`` layout on every call.
"""

from __future__ import annotations

import functools
import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

BACKENDS = ("auto", "torch", "spconv")
# result of the one-time spconv check per layer kind ("subm", "conv"): "ok" or the reason
_SPCONV_CHECK: dict[str, str] = {}


@dataclass
class SparseTensor:
    """Active BEV sites of a batch: ``features`` (M, C) at ``coords`` (M, 3) int64 [b, y, x].

    ``coords`` rows must be unique. ``cache`` holds rulebooks computed for these sites; tensors
    with the same sites (the outputs of submanifold layers) share the same dict.
    """

    features: Tensor
    coords: Tensor
    spatial_shape: tuple[int, int]
    batch_size: int
    cache: dict[Any, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.features.dim() != 2 or self.coords.dim() != 2 or self.coords.shape[1] != 3:
            raise ValueError(
                f"SparseTensor: features must be (M, C) and coords (M, 3), got "
                f"{tuple(self.features.shape)} and {tuple(self.coords.shape)}"
            )
        if self.features.shape[0] != self.coords.shape[0]:
            raise ValueError(
                f"SparseTensor: {self.features.shape[0]} feature rows but "
                f"{self.coords.shape[0]} coordinates"
            )
        if self.coords.dtype != torch.int64:
            raise ValueError(f"SparseTensor: coords must be int64, got {self.coords.dtype}")
        self.spatial_shape = (int(self.spatial_shape[0]), int(self.spatial_shape[1]))

    @property
    def num_sites(self) -> int:
        return int(self.coords.shape[0])

    def replace_features(self, features: Tensor) -> SparseTensor:
        """Same sites (and shared rulebook cache), new features."""
        return SparseTensor(features, self.coords, self.spatial_shape, self.batch_size, self.cache)

    def to_dense(self, channels_last: bool = False) -> Tensor:
        """(B, C, H, W) with zeros at inactive sites; differentiable w.r.t. ``features``."""
        h, w = self.spatial_shape
        c = self.features.shape[1]
        flat = self.features.new_zeros(self.batch_size * h * w, c)
        flat = flat.index_copy(0, linear_keys(self.coords, self.spatial_shape), self.features)
        # (B, H, W, C) viewed as (B, C, H, W) is exactly the channels_last layout: no copy.
        dense = flat.view(self.batch_size, h, w, c).permute(0, 3, 1, 2)
        return dense if channels_last else dense.contiguous()


def linear_keys(coords: Tensor, shape_hw: tuple[int, int]) -> Tensor:
    """int64 key (b * H + y) * W + x of each [b, y, x] row (row-major over the dense grid)."""
    h, w = shape_hw
    return (coords[:, 0] * h + coords[:, 1]) * w + coords[:, 2]


def from_dense(dense: Tensor) -> SparseTensor:
    """Sites where any channel is non-zero (test and debugging helper)."""
    b, _, h, w = dense.shape
    coords = (dense != 0).any(1).nonzero().contiguous()
    feats = dense.permute(0, 2, 3, 1)[coords[:, 0], coords[:, 1], coords[:, 2]]
    return SparseTensor(feats, coords, (h, w), b)


# ----------------------------------------------------------------------------------------------
# Rulebooks


@dataclass
class Rulebook:
    """Per kernel offset k (row-major over kh x kw): rows in_idx[k] feed rows out_idx[k].

    ``identity_k`` is the offset whose pairs are (i, i) for all sites (the SubM centre), which
    the convolution handles as a plain matmul without gathers.
    """

    in_idx: list[Tensor]
    out_idx: list[Tensor]
    out_coords: Tensor
    out_shape: tuple[int, int]
    identity_k: int | None = None

    @property
    def num_out(self) -> int:
        return int(self.out_coords.shape[0])


def _index_grid(coords: Tensor, batch_size: int, shape_hw: tuple[int, int], pad: int) -> Tensor:
    """Dense (B, H + 2 pad, W + 2 pad) grid holding each site's row index, -1 elsewhere."""
    h, w = shape_hw
    grid = torch.full(
        (batch_size, h + 2 * pad, w + 2 * pad), -1, dtype=torch.int64, device=coords.device
    )
    grid[coords[:, 0], coords[:, 1] + pad, coords[:, 2] + pad] = torch.arange(
        coords.shape[0], device=coords.device
    )
    return grid


def subm_rulebook(x: SparseTensor, kernel_size: int) -> Rulebook:
    """Submanifold rulebook: outputs exactly at the input sites."""
    r = kernel_size // 2
    rows = torch.arange(x.num_sites, device=x.coords.device)
    grid = _index_grid(x.coords, x.batch_size, x.spatial_shape, r)
    b, y, xx = x.coords.unbind(1)
    in_idx, out_idx = [], []
    centre = r * kernel_size + r
    for ky in range(kernel_size):
        for kx in range(kernel_size):
            if ky * kernel_size + kx == centre:
                in_idx.append(rows)
                out_idx.append(rows)
                continue
            # output (y, x) reads input (y + ky - r, x + kx - r); the grid is padded by r.
            nb = grid[b, y + ky, xx + kx]
            hit = nb >= 0
            in_idx.append(nb[hit])
            out_idx.append(rows[hit])
    return Rulebook(in_idx, out_idx, x.coords, x.spatial_shape, identity_k=centre)


def strided_rulebook(x: SparseTensor, kernel_size: int, stride: int, padding: int) -> Rulebook:
    """Regular (strided) sparse conv rulebook: outputs at every site any input reaches."""
    h, w = x.spatial_shape
    ho = (h + 2 * padding - kernel_size) // stride + 1
    wo = (w + 2 * padding - kernel_size) // stride + 1
    b, y, xx = x.coords.unbind(1)
    rows = torch.arange(x.num_sites, device=x.coords.device)
    keys, ins, counts = [], [], []
    for ky in range(kernel_size):
        for kx in range(kernel_size):
            # input y = oy * stride - padding + ky  =>  oy = (y + padding - ky) / stride
            ny = y + (padding - ky)
            nx = xx + (padding - kx)
            ok = (ny >= 0) & (nx >= 0) & (ny % stride == 0) & (nx % stride == 0)
            oy = torch.div(ny, stride, rounding_mode="floor")
            ox = torch.div(nx, stride, rounding_mode="floor")
            ok &= (oy < ho) & (ox < wo)
            keys.append(((b * ho + oy) * wo + ox)[ok])
            ins.append(rows[ok])
            counts.append(int(keys[-1].shape[0]))
    all_keys = torch.cat(keys)
    # sorted unique output keys -> deterministic output order (b, y, x row-major)
    out_keys, inverse = torch.unique(all_keys, sorted=True, return_inverse=True)
    out_idx = list(torch.split(inverse, counts))
    plane = ho * wo
    out_coords = torch.stack(
        (out_keys // plane, (out_keys % plane) // wo, out_keys % wo), dim=1
    )
    return Rulebook(ins, out_idx, out_coords, (ho, wo), identity_k=None)


@dataclass
class NeighborTable:
    """Per output site, the input row under each kernel offset (row-major over kh x kw, as in
    ``Rulebook``); where no input site lies, the row is ``num_in`` (a zero row appended to the
    input features)."""

    index: Tensor           # (M_out, kh * kw) int64
    out_coords: Tensor
    out_shape: tuple[int, int]
    num_in: int

    @property
    def num_out(self) -> int:
        return int(self.out_coords.shape[0])


def _offsets(kernel_size: int, device: torch.device) -> tuple[Tensor, Tensor]:
    """(1, k*k) row and column offsets, row-major over the kernel."""
    k = torch.arange(kernel_size, device=device)
    ky, kx = torch.meshgrid(k, k, indexing="ij")
    return ky.reshape(1, -1), kx.reshape(1, -1)


def subm_neighbors(x: SparseTensor, kernel_size: int) -> NeighborTable:
    """Neighbour table of a submanifold convolution (outputs at the input sites)."""
    r = kernel_size // 2
    grid = _index_grid(x.coords, x.batch_size, x.spatial_shape, r)
    ky, kx = _offsets(kernel_size, x.coords.device)
    b, y, xx = x.coords.unbind(1)
    # output (y, x) reads input (y + ky - r, x + kx - r); the grid is padded by r.
    nb = grid[b[:, None], y[:, None] + ky, xx[:, None] + kx]
    nb = torch.where(nb >= 0, nb, x.num_sites)
    return NeighborTable(nb, x.coords, x.spatial_shape, x.num_sites)


def strided_neighbors(x: SparseTensor, kernel_size: int, stride: int, padding: int
                      ) -> NeighborTable:
    """Neighbour table of a regular (strided) sparse convolution. Its output sites are those
    of ``strided_rulebook`` in the same (b, y, x) order: every cell whose window holds an
    active input, i.e. the max-pool of the occupancy with the convolution's geometry."""
    h, w = x.spatial_shape
    b, y, xx = x.coords.unbind(1)
    occ = torch.zeros(x.batch_size, 1, h, w, device=x.coords.device)
    occ[b, 0, y, xx] = 1.0
    reach = F.max_pool2d(occ, kernel_size, stride, padding)[:, 0] > 0     # (B, ho, wo)
    out_coords = reach.nonzero()                                           # row-major order
    grid = _index_grid(x.coords, x.batch_size, x.spatial_shape, padding)
    ky, kx = _offsets(kernel_size, x.coords.device)
    ob, oy, ox = out_coords.unbind(1)
    # output (oy, ox) reads input (oy * stride - padding + ky, ...); the grid is padded by
    # ``padding``, and the furthest row read, (ho - 1) * stride + k - 1, lies inside it.
    nb = grid[ob[:, None], oy[:, None] * stride + ky, ox[:, None] * stride + kx]
    nb = torch.where(nb >= 0, nb, x.num_sites)
    return NeighborTable(nb, out_coords, tuple(reach.shape[1:]), x.num_sites)


def get_neighbors(
    x: SparseTensor, kernel_size: int, stride: int, padding: int, subm: bool
) -> NeighborTable:
    """Cached neighbour table for ``x``'s sites (SubM layers of a stage share one)."""
    key = ("subm_nb", kernel_size) if subm else ("conv_nb", kernel_size, stride, padding)
    return _cached(x, key, lambda: subm_neighbors(x, kernel_size) if subm
                   else strided_neighbors(x, kernel_size, stride, padding))


# rows per gather of the neighbour convolution: bounds its (rows, k*k*Cin) buffer
_NEIGHBOR_CHUNK = 32768


def neighbor_conv(feats: Tensor, weight: Tensor, nt: NeighborTable) -> Tensor:
    """A [Cout, Cin, kh, kw] weight through a neighbour table, (M_in, Cin) -> (M_out, Cout);
    no autograd (``rulebook_conv`` is the differentiable form of the same sums)."""
    cout, cin, kh, kw = weight.shape
    # [Cout, Cin, kh, kw] -> [kh*kw*Cin, Cout]: offset-major, matching the gathered rows
    w = weight.permute(2, 3, 1, 0).reshape(kh * kw * cin, cout)
    feats, w = autocast_inputs(feats, w)
    padded = torch.cat((feats, feats.new_zeros(1, cin)))
    out = feats.new_empty(nt.num_out, cout)
    for s in range(0, nt.num_out, _NEIGHBOR_CHUNK):     # a few chunks at most
        idx = nt.index[s:s + _NEIGHBOR_CHUNK]
        gathered = padded.index_select(0, idx.reshape(-1)).view(idx.shape[0], kh * kw * cin)
        torch.mm(gathered, w, out=out[s:s + _NEIGHBOR_CHUNK])
    return out


def get_rulebook(
    x: SparseTensor, kernel_size: int, stride: int, padding: int, subm: bool
) -> Rulebook:
    """Cached rulebook for ``x``'s sites (computed once per site set and geometry)."""
    key = ("subm", kernel_size) if subm else ("conv", kernel_size, stride, padding)
    return _cached(x, key, lambda: subm_rulebook(x, kernel_size) if subm
                   else strided_rulebook(x, kernel_size, stride, padding))


def _cached(x: SparseTensor, key: tuple[Any, ...], build: Callable[[], Any]) -> Any:
    """``x.cache[key]``, built once (without autograd) when missing."""
    table = x.cache.get(key)
    if table is None:
        with torch.no_grad():
            table = build()
        x.cache[key] = table
    return table


# ----------------------------------------------------------------------------------------------
# The convolution itself


def _conv_forward(feats: Tensor, w: Tensor, rb: Rulebook) -> Tensor:
    out = feats.new_zeros(rb.num_out, w.shape[2])
    for k in range(w.shape[0]):
        if k == rb.identity_k:
            out += feats @ w[k]
            continue
        ii = rb.in_idx[k]
        if ii.numel():
            out.index_add_(0, rb.out_idx[k], feats.index_select(0, ii) @ w[k])
    return out


class _RulebookConvFn(torch.autograd.Function):
    """Custom autograd: recomputes the per-offset gathers in backward instead of storing them."""

    @staticmethod
    def forward(ctx: Any, feats: Tensor, w: Tensor, rb: Rulebook) -> Tensor:  # noqa: D401
        ctx.rb = rb
        ctx.save_for_backward(feats, w)
        return _conv_forward(feats, w, rb)

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad_out: Tensor) -> tuple[Tensor | None, Tensor | None, None]:
        feats, w = ctx.saved_tensors
        rb: Rulebook = ctx.rb
        need_f, need_w = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        grad_out = grad_out.contiguous()
        gf = torch.zeros_like(feats) if need_f else None
        gw = torch.zeros_like(w) if need_w else None
        for k in range(w.shape[0]):
            if k == rb.identity_k:
                if need_w:
                    gw[k] = feats.t() @ grad_out
                if need_f:
                    gf += grad_out @ w[k].t()
                continue
            ii = rb.in_idx[k]
            if not ii.numel():
                continue
            go = grad_out.index_select(0, rb.out_idx[k])
            if need_w:
                gw[k] = feats.index_select(0, ii).t() @ go
            if need_f:
                gf.index_add_(0, ii, go @ w[k].t())
        return gf, gw, None


def rulebook_conv(
    feats: Tensor, weight: Tensor, rb: Rulebook, custom_autograd: bool = True
) -> Tensor:
    """Apply a [Cout, Cin, kh, kw] weight through a rulebook; (M_in, Cin) -> (M_out, Cout)."""
    cout, cin, kh, kw = weight.shape
    # [Cout, Cin, kh, kw] -> [kh*kw, Cin, Cout], offset k = ky * kw + kx as in the rulebook
    w = weight.permute(2, 3, 1, 0).reshape(kh * kw, cin, cout)
    feats, w = autocast_inputs(feats, w)
    with torch.autocast(feats.device.type, enabled=False):
        if custom_autograd:
            return _RulebookConvFn.apply(feats, w.contiguous(), rb)
        return _conv_forward(feats, w, rb)  # plain autograd through index_select / index_add_


def autocast_inputs(*tensors: Tensor) -> tuple[Tensor, ...]:
    """Cast to the active autocast dtype (AMP) so that a custom Function, run with autocast
    off, sees one dtype in forward and backward (mixed fp16/fp32 index_add_ would fail)."""
    dev = tensors[0].device.type
    if not torch.is_autocast_enabled(dev):
        return tensors
    dt = torch.get_autocast_dtype(dev)
    return tuple(t.to(dt) for t in tensors)


# ----------------------------------------------------------------------------------------------
# Backend selection and the optional spconv adapter


@functools.lru_cache(maxsize=1)
def _spconv_module() -> Any:
    """Import spconv.pytorch once; None when it is not installed or fails to import."""
    try:
        import spconv.pytorch as spconv  # type: ignore[import-not-found]
    except Exception:  # noqa: BLE001 - any import failure means "not available"
        return None
    return spconv


def spconv_available() -> bool:
    return _spconv_module() is not None


def check_backend(requested: str) -> None:
    """Validate a configured backend name at build time (clear errors before any forward)."""
    if requested not in BACKENDS:
        raise ValueError(
            f"sparse_backend {requested!r} is unknown; valid backends: {', '.join(BACKENDS)}"
        )
    if requested == "spconv" and not spconv_available():
        raise RuntimeError(
            "sparse_backend 'spconv' was requested but spconv is not importable "
            "(install e.g. spconv-cu126 on a CUDA machine), or use sparse_backend 'auto'/'torch'"
        )


def resolve_backend(requested: str, device: torch.device) -> str:
    """The backend actually used for a tensor on ``device``: spconv only on CUDA."""
    check_backend(requested)
    if requested == "torch":
        return "torch"
    if device.type != "cuda":
        if requested == "spconv":
            raise RuntimeError(
                "sparse_backend 'spconv' runs only on CUDA: spconv 2.3's CPU path has no "
                "backward and races under OpenMP (shared/notes/compute.md); use 'auto' or 'torch'"
            )
        return "torch"
    return "spconv" if spconv_available() else "torch"


# [Cout, Cin, kh, kw] -> candidate spconv layouts: 2.x KRSC [Cout, kh, kw, Cin] (preferred),
# 1.x / 2.0 native HWIO [kh, kw, Cin, Cout] and [kh, kw, Cout, Cin]
_SPCONV_LAYOUTS = ((0, 2, 3, 1), (2, 3, 1, 0), (2, 3, 0, 1))


def to_spconv_layout(weight: Tensor, target_shape: tuple[int, ...]) -> Tensor:
    """Permute a dense Conv2d weight to the layout of a spconv module's weight (by its shape)."""
    for perm in _SPCONV_LAYOUTS:
        if tuple(weight.shape[i] for i in perm) == tuple(target_shape):
            return weight.permute(*perm).contiguous()
    raise RuntimeError(
        f"spconv weight layout {tuple(target_shape)} does not match a permutation of "
        f"{tuple(weight.shape)} [Cout, Cin, kh, kw]"
    )


class _SparseConvBase(nn.Module):
    """Shared parameters and dispatch for SubMConv2d and SparseConv2d."""

    subm: bool = False

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int,
        stride: int,
        padding: int,
        bias: bool,
        backend: str,
        indice_key: str | None,
    ) -> None:
        super().__init__()
        check_backend(backend)
        self.in_channels, self.out_channels = in_channels, out_channels
        self.kernel_size, self.stride, self.padding = kernel_size, stride, padding
        self.backend = backend
        self.indice_key = indice_key
        self.weight = nn.Parameter(torch.empty(out_channels, in_channels, kernel_size, kernel_size))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        nn.init.kaiming_uniform_(self.weight, a=math.sqrt(5))  # as nn.Conv2d
        self._spconv_impl: nn.Module | None = None

    def extra_repr(self) -> str:
        return (
            f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
            f"stride={self.stride}, padding={self.padding}, backend={self.backend}"
        )

    def forward(self, x: SparseTensor) -> SparseTensor:
        if x.features.shape[1] != self.in_channels:
            raise ValueError(
                f"{type(self).__name__}: expected {self.in_channels} input channels, "
                f"got {x.features.shape[1]}"
            )
        if resolve_backend(self.backend, x.features.device) == "spconv":
            return self._forward_spconv_checked(x)
        return self._forward_torch(x)

    def _forward_torch(self, x: SparseTensor) -> SparseTensor:
        if torch.is_grad_enabled() and (x.features.requires_grad or self.weight.requires_grad):
            rb: Rulebook | NeighborTable = get_rulebook(
                x, self.kernel_size, self.stride, self.padding, self.subm)
            out = rulebook_conv(x.features, self.weight, rb)
        else:       # inference: the neighbour-table form of the same convolution
            rb = get_neighbors(x, self.kernel_size, self.stride, self.padding, self.subm)
            out = neighbor_conv(x.features, self.weight, rb)
        if self.bias is not None:
            out = out + self.bias
        if self.subm:
            return x.replace_features(out)
        return SparseTensor(out, rb.out_coords, rb.out_shape, x.batch_size)

    def _forward_spconv_checked(self, x: SparseTensor) -> SparseTensor:
        """spconv, after a one-time check (per layer kind) against the torch backend: the adapter
        could not be tested where it was written, so 'auto' falls back to torch (with a
        warning) if spconv fails or disagrees; an explicit 'spconv' raises instead."""
        kind = "subm" if self.subm else "conv"
        state = _SPCONV_CHECK.get(kind)
        if state is None:
            state = self._self_check(x)
            _SPCONV_CHECK[kind] = state
            if state != "ok" and self.backend == "auto":
                warnings.warn(f"spconv {kind} disabled, using the torch backend: {state}",
                              stacklevel=2)
        if state == "ok":
            return self._forward_spconv(x)
        if self.backend == "spconv":
            raise RuntimeError(f"sparse_backend 'spconv' failed its check against the torch "
                               f"backend ({kind}): {state}")
        return self._forward_torch(x)

    def _self_check(self, x: SparseTensor) -> str:
        try:
            with torch.no_grad(), torch.autocast(x.features.device.type, enabled=False):
                f = x.features.detach().float()
                a = self._forward_spconv(SparseTensor(f, x.coords, x.spatial_shape, x.batch_size))
                b = self._forward_torch(SparseTensor(f, x.coords, x.spatial_shape, x.batch_size))
                if a.spatial_shape != b.spatial_shape or a.num_sites != b.num_sites:
                    return (f"output sites differ: {a.num_sites} at {a.spatial_shape} vs "
                            f"{b.num_sites} at {b.spatial_shape}")
                da, db = a.to_dense(), b.to_dense()
                err = float((da - db).abs().max()) if db.numel() else 0.0
                tol = 1e-3 * (1.0 + (float(db.abs().max()) if db.numel() else 0.0))
                return "ok" if err <= tol else f"max difference {err:.3g} > {tol:.3g}"
        except Exception as exc:  # noqa: BLE001 - any failure disables the backend
            return f"{type(exc).__name__}: {exc}"

    def _forward_spconv(self, x: SparseTensor) -> SparseTensor:
        spconv = _spconv_module()
        if self._spconv_impl is None:
            cls = spconv.SubMConv2d if self.subm else spconv.SparseConv2d
            kw = {} if self.subm else {"stride": self.stride, "padding": self.padding}
            # not registered as a submodule: its own weight never reaches the state_dict
            object.__setattr__(self, "_spconv_impl", cls(
                self.in_channels, self.out_channels, self.kernel_size, bias=False,
                indice_key=self.indice_key if self.subm else None, **kw,
            ))
        impl = self._spconv_impl.to(x.features.device)
        sp = x.cache.get("spconv")
        if sp is None:
            sp = spconv.SparseConvTensor(
                x.features, x.coords.int().contiguous(), list(x.spatial_shape), x.batch_size
            )
        else:
            sp = sp.replace_feature(x.features)
        w = to_spconv_layout(self.weight, tuple(impl.weight.shape))
        out = torch.func.functional_call(impl, {"weight": w}, (sp,))
        feats = out.features if self.bias is None else out.features + self.bias
        if self.subm:
            y = x.replace_features(feats)
            y.cache["spconv"] = out
            return y
        y = SparseTensor(
            feats, out.indices.long(), tuple(out.spatial_shape), x.batch_size
        )
        y.cache["spconv"] = out
        return y


class SubMConv2d(_SparseConvBase):
    """Submanifold 2D sparse convolution: outputs only at the input's active sites."""

    subm = True

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 3,
        bias: bool = False,
        backend: str = "auto",
        indice_key: str | None = None,
    ) -> None:
        if kernel_size % 2 != 1:
            raise ValueError(f"SubMConv2d: kernel_size must be odd, got {kernel_size}")
        super().__init__(
            in_channels, out_channels, kernel_size, 1, kernel_size // 2, bias, backend, indice_key
        )


class SparseConv2d(_SparseConvBase):
    """Regular strided 2D sparse convolution: outputs at every site an active input reaches."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 3,
        stride: int = 2,
        padding: int = 1,
        bias: bool = False,
        backend: str = "auto",
    ) -> None:
        super().__init__(
            in_channels, out_channels, kernel_size, stride, padding, bias, backend, None
        )


class SparseBatchNorm(nn.Module):
    """BatchNorm over the active sites only (inactive sites stay exactly zero).

    Wraps a plain ``BatchNorm1d`` (not a subclass), so ``nn.SyncBatchNorm.convert_sync_batchnorm``
    converts the inner layer and keeps this wrapper working under DDP.
    """

    def __init__(self, num_features: int, eps: float = 1e-3, momentum: float = 0.1) -> None:
        super().__init__()
        self.bn = nn.BatchNorm1d(num_features, eps=eps, momentum=momentum)

    def forward(self, x: SparseTensor) -> SparseTensor:
        f, bn = x.features, self.bn
        if self.training and f.shape[0] < 2:
            # batch statistics need >= 2 rows; normalize with the running statistics instead
            out = F.batch_norm(f, bn.running_mean, bn.running_var, bn.weight, bn.bias, False,
                               0.0, bn.eps)
        else:
            out = bn(f)
        return x.replace_features(out)


class SparseReLU(nn.Module):
    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace_features(F.relu(x.features))


def sparse_block(
    in_channels: int,
    out_channels: int,
    *,
    subm: bool,
    backend: str = "auto",
    indice_key: str | None = None,
) -> nn.Sequential:
    """3x3 sparse conv (SubM, or strided 2 with padding 1) + BN + ReLU, no conv bias."""
    conv: nn.Module
    if subm:
        conv = SubMConv2d(in_channels, out_channels, 3, backend=backend, indice_key=indice_key)
    else:
        conv = SparseConv2d(in_channels, out_channels, 3, 2, 1, backend=backend)
    return nn.Sequential(conv, SparseBatchNorm(out_channels, eps=1e-3), SparseReLU())
