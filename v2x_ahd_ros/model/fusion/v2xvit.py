"""V2X-ViT: heterogeneous multi-agent self-attention (agent types, delay encoding) plus
multi-scale window attention.

Paper: R. Xu, H. Xiang, Z. Tu, X. Xia, M.-H. Yang, J. Ma, "V2X-ViT: Vehicle-to-Everything
Cooperative Perception with Vision Transformer", ECCV 2022 (Sec. 3.3-3.4).

Per layer, on the warped agent maps (B, L, dim, H, W):
- delay-aware positional encoding (before the layers): each agent's time delay (in units of
  ``delay_unit_s``, the 100 ms of the paper's frames) goes through a sinusoid over channels and a
  linear map, and is added to that agent's whole map (the ego's delay is 0);
- HMSA, per cell across agents: type-dependent Q/K/V/output projections (vehicle or
  infrastructure, ``FusionInput.agent_types``), and an edge-type-dependent (type_i, type_j)
  per-head diagonal weight and bias on the attention scores; absent agents and out-of-view cells
  are masked out of the keys;
- MSwin, per agent across space: window self-attention in parallel branches of window sizes
  ``windows`` (non-overlapping windows, heads of their own), averaged and projected.
The ego's output token is the fused map. Simplified: one encoder layer by default (the paper
stacks 3), no relative position bias and no split-attention branch merger in MSwin (a mean), no
feed-forward block, pre-norm residuals; the time delay is read from the message stamps live and is
0 in training unless the batch simulates latency.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ...config import ConfigError
from . import register_fusion
from .base import FusionBase, FusionInput, regroup


@dataclass(frozen=True)
class V2XViTConfig:
    """``dim`` token channels (1x1 conv in -> dim first), ``heads`` per attention, ``windows``
    window sizes of the MSwin branches (cells), ``layers`` HMSA + MSwin blocks, ``num_types``
    agent types (0 vehicle, 1 infrastructure), ``delay_unit_s`` the delay encoding's unit."""

    dim: int = 64
    heads: int = 2
    windows: tuple[int, ...] = (4, 8)
    layers: int = 1
    num_types: int = 2
    delay_unit_s: float = 0.1

    def __post_init__(self) -> None:
        for name in ("dim", "heads", "layers", "num_types"):
            value = getattr(self, name)
            if isinstance(value, bool) or not value > 0:
                raise ConfigError(f"{name}: must be positive, got {value!r}")
        if self.dim % self.heads:
            raise ConfigError(f"heads: {self.heads} does not divide dim {self.dim}")
        if not self.windows or min(self.windows) < 1:
            raise ConfigError(f"windows: need positive window sizes, got {self.windows}")
        if not self.delay_unit_s > 0:
            raise ConfigError(f"delay_unit_s: must be positive, got {self.delay_unit_s}")


def delay_encoding(delay: Tensor, dim: int) -> Tensor:
    """(n,) delays (in units) -> (n, dim) sinusoids: sin / cos of delay / 10000^(2i/dim)."""
    i = torch.arange(dim // 2 + dim % 2, device=delay.device, dtype=torch.float32)
    freq = torch.exp(-math.log(10000.0) * 2 * i / dim)
    ang = delay.float()[:, None] * freq[None]
    return torch.cat([ang.sin(), ang.cos()], 1)[:, :dim]


class HeteroAttention(nn.Module):
    """HMSA over the L agents of each cell; tokens (N, L, dim), types (N, L), valid (N, L)."""

    def __init__(self, dim: int, heads: int, num_types: int) -> None:
        super().__init__()
        self.heads, self.head_dim = heads, dim // heads
        self.qkv = nn.ModuleList(nn.Linear(dim, 3 * dim) for _ in range(num_types))
        self.out = nn.ModuleList(nn.Linear(dim, dim) for _ in range(num_types))
        self.edge_w = nn.Parameter(torch.ones(num_types, num_types, heads, self.head_dim))
        self.edge_b = nn.Parameter(torch.zeros(num_types, num_types, heads))
        self.norm = nn.LayerNorm(dim)

    @staticmethod
    def _by_type(mods: nn.ModuleList, x: Tensor, types: Tensor) -> Tensor:
        # Every type's projection on every token, then the token's own type picked (2 types:
        # cheaper than gathering per-token weight matrices).
        outs = torch.stack([m(x) for m in mods])                    # (T, N, L, d)
        idx = types[None, :, :, None].expand(1, *outs.shape[1:])
        return outs.gather(0, idx)[0]

    def forward(self, x: Tensor, types: Tensor, valid: Tensor) -> Tensor:
        n, l, d = x.shape
        hd = self.head_dim
        q, k, v = self._by_type(self.qkv, self.norm(x), types).split(d, dim=-1)
        q, k, v = (t.view(n, l, self.heads, hd) for t in (q, k, v))
        w = self.edge_w[types[:, :, None], types[:, None, :]]          # (N, L, L, h, hd)
        bias = self.edge_b[types[:, :, None], types[:, None, :]]       # (N, L, L, h)
        scores = (q[:, :, None] * w * k[:, None]).sum(-1) / math.sqrt(hd) + bias
        scores = scores.masked_fill(~valid[:, None, :, None], float("-inf"))
        attn = scores.softmax(dim=2)                                    # over keys
        out = (attn[..., None] * v[:, None]).sum(2).reshape(n, l, d)
        return x + self._by_type(self.out, out, types)


class WindowAttention(nn.Module):
    """Self-attention inside non-overlapping ws x ws windows of each map (one MSwin branch)."""

    def __init__(self, dim: int, heads: int, window: int) -> None:
        super().__init__()
        self.heads, self.window = heads, window
        self.qkv = nn.Linear(dim, 3 * dim)

    def forward(self, x: Tensor, valid: Tensor) -> Tensor:
        """x (M, H, W, dim), valid (M, H, W) -> (M, H, W, dim)."""
        m, h, w, d = x.shape
        ws = self.window
        ph, pw = (-h) % ws, (-w) % ws
        if ph or pw:                             # pad to whole windows; padding is invalid
            x = F.pad(x, (0, 0, 0, pw, 0, ph))
            valid = F.pad(valid, (0, pw, 0, ph), value=False)
        hp, wp = h + ph, w + pw
        win = (x.view(m, hp // ws, ws, wp // ws, ws, d).permute(0, 1, 3, 2, 4, 5)
               .reshape(-1, ws * ws, d))
        vwin = (valid.view(m, hp // ws, ws, wp // ws, ws).permute(0, 1, 3, 2, 4)
                .reshape(-1, ws * ws))
        hd = d // self.heads
        q, k, v = (t.view(t.shape[0], ws * ws, self.heads, hd).transpose(1, 2)
                   for t in self.qkv(win).split(d, dim=-1))
        scores = (q @ k.transpose(-1, -2)) / math.sqrt(hd)           # (nw, heads, T, T)
        # A window without a valid cell attends uniformly (finite, and never read: its cells
        # are masked in the next HMSA and are not the ego's).
        scores = scores.masked_fill(~vwin[:, None, None, :], torch.finfo(scores.dtype).min)
        out = (scores.softmax(-1) @ v).transpose(1, 2).reshape(-1, ws * ws, d)
        out = (out.view(m, hp // ws, wp // ws, ws, ws, d).permute(0, 1, 3, 2, 4, 5)
               .reshape(m, hp, wp, d))
        return out[:, :h, :w]


class MSwin(nn.Module):
    def __init__(self, dim: int, heads: int, windows: tuple[int, ...]) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.branches = nn.ModuleList(WindowAttention(dim, heads, ws) for ws in windows)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor, valid: Tensor) -> Tensor:
        y = self.norm(x)
        out = torch.stack([b(y, valid) for b in self.branches]).mean(0)
        return x + self.proj(out)


@register_fusion("v2xvit", config=V2XViTConfig)
class V2XViTFusion(FusionBase):
    permutation_invariant = True

    def __init__(self, in_channels: int, cfg: V2XViTConfig) -> None:
        super().__init__(in_channels, cfg)
        self.proj_in = nn.Conv2d(in_channels, cfg.dim, 1)
        self.delay_proj = nn.Linear(cfg.dim, cfg.dim)
        self.hmsa = nn.ModuleList(HeteroAttention(cfg.dim, cfg.heads, cfg.num_types)
                                  for _ in range(cfg.layers))
        self.mswin = nn.ModuleList(MSwin(cfg.dim, cfg.heads, tuple(cfg.windows))
                                   for _ in range(cfg.layers))
        self.out_channels = cfg.dim

    def forward(self, inp: FusionInput) -> Tensor:
        inp.check()
        types = inp.agent_types
        if types.numel() and (int(types.min()) < 0 or int(types.max()) >= self.cfg.num_types):
            raise ValueError(f"v2xvit: agent_types must lie in [0, {self.cfg.num_types}), got "
                             f"{sorted(set(types.tolist()))}")
        if not bool(torch.isfinite(inp.time_delay).all()):
            raise ValueError("v2xvit: time_delay must be finite")
        f = self.proj_in(inp.features)
        dpe = self.delay_proj(delay_encoding(inp.time_delay / self.cfg.delay_unit_s, f.shape[1]))
        x, mask = self.warp_and_regroup(inp.replace(features=f + dpe[:, :, None, None]))
        b, l, d, h, w = x.shape
        t, _ = regroup(types, inp.record_len)                      # (B, L), padding 0
        present = mask.flatten(2).any(-1)                          # (B, L)
        for hmsa, mswin in zip(self.hmsa, self.mswin, strict=True):
            tok = x.permute(0, 3, 4, 1, 2).reshape(b * h * w, l, d)
            tt = t[:, None, None, :].expand(b, h, w, l).reshape(-1, l)
            valid = mask.permute(0, 2, 3, 1).reshape(-1, l)
            tok = hmsa(tok, tt, valid)
            maps = tok.view(b, h, w, l, d).permute(0, 3, 1, 2, 4)    # (B, L, H, W, d)
            # MSwin on the maps of present agents only (padding slots stay as they are).
            flat, fmask = maps.reshape(b * l, h, w, d), mask.reshape(b * l, h, w)
            idx = present.reshape(-1).nonzero(as_tuple=True)[0]
            flat = flat.index_copy(0, idx, mswin(flat[idx], fmask[idx]))
            x = flat.view(b, l, h, w, d).permute(0, 1, 4, 2, 3)
        return x[:, 0].contiguous()
