"""Multi-head self-attention fusion per BEV cell across agents (paper Sec. 3, Table 1).

Per cell, the agents' features are tokens: Linear C -> dim (the "neck"), multi-head attention
with distinct W_q/W_k/W_v (dim -> heads * head_dim each), scale 1/sqrt(head_dim), W_o
(heads * head_dim -> dim), then Linear dim -> dim. The fused cell is the ego's output token, so
only the ego's query is computed: identical to full self-attention read at the ego token, at
1/L of the query cost. Keys of absent agents and of cells outside an agent's warped view are
masked; the ego's own key is always valid, so every softmax has support.

Paper: 384 -> 256, 3 heads. 256 is not divisible by 3: each head has round(256/3) = 85 channels
(``MSAConfig.head_dim`` overrides), the concatenation (255) goes back to 256 through W_o.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from ...config import ConfigError
from . import register_fusion
from .base import FusionBase


@dataclass(frozen=True)
class MSAConfig:
    """Linear C->dim, ``heads``-head attention over the agents of each BEV cell, Linear dim->dim
    (paper Table 1: 384->256, 3 heads). ``head_dim`` 0 = round(dim/heads) (85 for the paper); the
    concatenated heads (3 x 85 = 255) go back to ``dim`` through W_o.

    ``init``: "default" (PyTorch's Linear init) or "identity": neck, W_v, W_o and the output
    Linear start as identities with zero bias (W_q, W_k as default), so the module starts as an
    attention-weighted mean of the agents' features and a head warm-started from a single-agent
    detector reads what it was trained on. Needs ``dim`` = the input channels = heads x head_dim.
    """

    dim: int = 256
    heads: int = 3
    head_dim: int = 0
    init: str = "default"

    def __post_init__(self) -> None:
        for name in ("dim", "heads"):
            value = getattr(self, name)
            if isinstance(value, bool) or not value > 0:
                raise ConfigError(f"{name}: must be positive, got {value!r}")
        if self.head_dim < 0:
            raise ConfigError(f"head_dim: must be >= 0 (0 = round(dim/heads)), got {self.head_dim}")
        if self.init not in ("default", "identity"):
            raise ConfigError(f"init: must be 'default' or 'identity', got {self.init!r}")

    @property
    def resolved_head_dim(self) -> int:
        return self.head_dim or max(1, round(self.dim / self.heads))


@register_fusion("msa", config=MSAConfig)
class MSAFusion(FusionBase):
    def __init__(self, in_channels: int, cfg: MSAConfig) -> None:
        super().__init__(in_channels, cfg)
        self.heads = cfg.heads
        self.head_dim = cfg.resolved_head_dim
        inner = self.heads * self.head_dim
        self.out_channels = cfg.dim
        self.neck = nn.Linear(in_channels, cfg.dim)
        self.w_q = nn.Linear(cfg.dim, inner)
        self.w_k = nn.Linear(cfg.dim, inner)
        self.w_v = nn.Linear(cfg.dim, inner)
        self.w_o = nn.Linear(inner, cfg.dim)
        self.proj = nn.Linear(cfg.dim, cfg.dim)
        self.scale = 1.0 / math.sqrt(self.head_dim)
        if cfg.init == "identity":
            if not in_channels == cfg.dim == inner:
                raise ConfigError(
                    f"fusion.init: 'identity' needs dim = input channels = heads x head_dim, "
                    f"got input {in_channels}, dim {cfg.dim}, heads x head_dim {inner}")
            with torch.no_grad():
                for layer in (self.neck, self.w_v, self.w_o, self.proj):
                    layer.weight.copy_(torch.eye(cfg.dim))
                    layer.bias.zero_()

    def fuse(self, x: Tensor, mask: Tensor) -> Tensor:
        b, l, c, h, w = x.shape
        p = h * w
        # Channel-major throughout: each Linear is one batched GEMM W @ (C, H*W) per map (a 1x1
        # conv), so the (B, L, C, H, W) input is never transposed into per-cell tokens (that
        # copy cost more than the attention) and the output is (B, dim, H, W) as it stands.
        # Per cell the arithmetic is the token formulation's (``fuse_reference``).
        tok = _linear_cm(self.neck, x.reshape(b * l, c, p))                  # (B L, dim, P)
        q = _linear_cm(self.w_q, tok.view(b, l, -1, p)[:, 0])
        q = q.view(b, 1, self.heads, self.head_dim, p)
        k = _linear_cm(self.w_k, tok).view(b, l, self.heads, self.head_dim, p)
        v = _linear_cm(self.w_v, tok).view(b, l, self.heads, self.head_dim, p)
        scores = (q * k).sum(3) * self.scale                                  # (B, L, heads, P)
        scores = scores.masked_fill(~mask.reshape(b, l, 1, p), float("-inf"))
        attn = scores.softmax(dim=1)
        out = (attn[:, :, :, None] * v).sum(1).reshape(b, self.heads * self.head_dim, p)
        return _linear_cm(self.proj, _linear_cm(self.w_o, out)).view(b, self.out_channels, h, w)

    def fuse_reference(self, x: Tensor, mask: Tensor) -> Tensor:
        """The same attention on per-cell (N, L, C) tokens, as written first (for tests)."""
        b, l, c, h, w = x.shape
        tokens = self.neck(x.permute(0, 3, 4, 1, 2).reshape(b * h * w, l, c))   # (N, L, dim)
        valid = mask.permute(0, 2, 3, 1).reshape(b * h * w, l)
        n = tokens.shape[0]
        q = self.w_q(tokens[:, 0]).view(n, 1, self.heads, self.head_dim)
        k = self.w_k(tokens).view(n, l, self.heads, self.head_dim)
        v = self.w_v(tokens).view(n, l, self.heads, self.head_dim)
        scores = (q * k).sum(-1) * self.scale                                   # (N, L, heads)
        scores = scores.masked_fill(~valid[:, :, None], float("-inf"))
        attn = scores.softmax(dim=1)
        out = (attn[..., None] * v).sum(1).reshape(n, self.heads * self.head_dim)
        out = self.proj(self.w_o(out))
        return out.view(b, h, w, self.out_channels).permute(0, 3, 1, 2).contiguous()


def _linear_cm(layer: nn.Linear, x: Tensor) -> Tensor:
    """``layer`` on channel-major (N, C_in, P) -> (N, C_out, P): bias + W @ x as one bmm."""
    weight = layer.weight.expand(x.shape[0], *layer.weight.shape)
    if layer.bias is None:
        return torch.bmm(weight, x)
    return torch.baddbmm(layer.bias.view(1, -1, 1), weight, x)
