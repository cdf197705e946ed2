"""Building blocks named like Isaac-GR00T's (diffusers-style keys), so released weights map 1:1.

Key names produced here: `attn1.to_q|to_k|to_v|to_out.0`, `ff.net.0.proj`, `ff.net.2`,
`norm1.linear` (AdaLN), `timestep_embedder.linear_1|linear_2`, `layerN.W|b` (per-embodiment).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from univlat.config import PROJECTOR_INITS


class Attention(nn.Module):
    """Multi-head attention; cross-attention when `kv_dim` differs or context is passed.

    Dropout acts on the output projection (`to_out.1`), never on the attention probabilities,
    as in diffusers' `Attention` that GR00T uses."""

    def __init__(self, dim: int, heads: int, head_dim: int, kv_dim: int | None = None,
                 dropout: float = 0.0) -> None:
        super().__init__()
        inner = heads * head_dim
        self.heads, self.head_dim, self.dropout = heads, head_dim, dropout
        self.to_q = nn.Linear(dim, inner)
        self.to_k = nn.Linear(kv_dim or dim, inner)
        self.to_v = nn.Linear(kv_dim or dim, inner)
        self.to_out = nn.ModuleList([nn.Linear(inner, dim), nn.Dropout(dropout)])

    def project_kv(self, context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Keys and values (B, heads, S, head_dim); cacheable when the context is fixed."""
        B, S, _ = context.shape
        k = self.to_k(context).view(B, S, self.heads, self.head_dim).transpose(1, 2)
        v = self.to_v(context).view(B, S, self.heads, self.head_dim).transpose(1, 2)
        return k, v

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None,
                key_mask: torch.Tensor | None = None,
                kv: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        """x (B, L, D); context (B, S, Dkv) or None (self-attention); key_mask (B, S) bool,
        True = attend; kv: precomputed `project_kv(context)`."""
        B, L, _ = x.shape
        q = self.to_q(x).view(B, L, self.heads, self.head_dim).transpose(1, 2)
        k, v = kv if kv is not None else self.project_kv(x if context is None else context)
        attn_mask, empty = None, None
        if key_mask is not None:
            # A row with no valid key would give NaN; let it attend everywhere, then zero it.
            empty = ~key_mask.any(dim=-1)  # (B,)
            attn_mask = (key_mask | empty[:, None])[:, None, None, :]  # (B, 1, 1, S)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)
        out = out.transpose(1, 2).reshape(B, L, self.heads * self.head_dim)
        if empty is not None and bool(empty.any()):
            out = out.masked_fill(empty[:, None, None], 0.0)
        return self.to_out[1](self.to_out[0](out))


class GeluFeedForward(nn.Module):
    """GELU-tanh MLP with 4x width; keys `net.0.proj`, `net.2` as in diffusers' FeedForward."""

    def __init__(self, dim: int, inner_dim: int | None = None, dropout: float = 0.0,
                 final_dropout: bool = True) -> None:
        super().__init__()
        inner = inner_dim or 4 * dim
        proj = nn.Module()
        proj.proj = nn.Linear(dim, inner)
        self.net = nn.ModuleList([proj, nn.Dropout(dropout), nn.Linear(inner, dim)])
        self.final = nn.Dropout(dropout) if final_dropout else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = F.gelu(self.net[0].proj(x), approximate="tanh")
        return self.final(self.net[2](self.net[1](h)))


class AdaLayerNorm(nn.Module):
    """Non-affine LayerNorm modulated by the timestep embedding: LN(x) * (1 + scale) + shift."""

    def __init__(self, dim: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.linear = nn.Linear(dim, 2 * dim)
        self.norm = nn.LayerNorm(dim, eps=eps, elementwise_affine=False)

    def forward(self, x: torch.Tensor, temb: torch.Tensor) -> torch.Tensor:
        scale, shift = self.linear(F.silu(temb)).chunk(2, dim=-1)  # GR00T order: scale first
        return self.norm(x) * (1 + scale[:, None]) + shift[:, None]


class TransformerBlock(nn.Module):
    """Pre-norm attention + feed-forward; AdaLN on attention when `ada_norm`, as in GR00T's DiT."""

    def __init__(self, dim: int, heads: int, head_dim: int, kv_dim: int | None = None,
                 dropout: float = 0.0, ada_norm: bool = True, ff_dim: int | None = None) -> None:
        super().__init__()
        self.ada_norm = ada_norm
        self.is_cross = kv_dim is not None
        self.norm1 = AdaLayerNorm(dim) if ada_norm else nn.LayerNorm(dim)
        self.attn1 = Attention(dim, heads, head_dim, kv_dim=kv_dim, dropout=dropout)
        self.attn_dropout = nn.Dropout(dropout)
        self.norm3 = nn.LayerNorm(dim, elementwise_affine=not ada_norm)
        self.ff = GeluFeedForward(dim, inner_dim=ff_dim, dropout=dropout)

    def forward(self, x: torch.Tensor, temb: torch.Tensor | None = None,
                context: torch.Tensor | None = None, key_mask: torch.Tensor | None = None,
                kv: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        h = self.norm1(x, temb) if self.ada_norm else self.norm1(x)
        x = x + self.attn_dropout(self.attn1(h, context=context, key_mask=key_mask, kv=kv))
        return x + self.ff(self.norm3(x))


def diffusion_timestep_features(t: torch.Tensor, dim: int = 256) -> torch.Tensor:
    """As diffusers' `Timesteps(dim, flip_sin_to_cos=True, downscale_freq_shift=1)`:
    (B,) -> (B, dim)."""
    half = dim // 2
    exponent = -math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=t.device)
    freqs = torch.exp(exponent / (half - 1))
    angles = t.float()[:, None] * freqs[None]
    return torch.cat([torch.cos(angles), torch.sin(angles)], dim=-1)


def sinusoidal_encoding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal encoding of a (B, T) tensor -> (B, T, dim), [sin | cos] halves."""
    half = dim // 2
    exponent = -math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=t.device) / half
    angles = t.float()[..., None] * torch.exp(exponent)
    return torch.cat([torch.sin(angles), torch.cos(angles)], dim=-1)


class TimestepEncoder(nn.Module):
    """Discrete timestep bucket -> embedding used by every AdaLN in the DiT."""

    def __init__(self, dim: int, freq_dim: int = 256) -> None:
        super().__init__()
        self.freq_dim = freq_dim
        embedder = nn.Module()
        embedder.linear_1 = nn.Linear(freq_dim, dim)
        embedder.linear_2 = nn.Linear(dim, dim)
        self.timestep_embedder = embedder

    def forward(self, t_bucket: torch.Tensor) -> torch.Tensor:
        e = self.timestep_embedder
        h = diffusion_timestep_features(t_bucket, self.freq_dim).to(e.linear_1.weight.dtype)
        return e.linear_2(F.silu(e.linear_1(h)))


def projector_std(init: str, in_dim: int) -> float:
    """Initial weight std of a category-specific projector.

    "gr00t": N(0, 0.02), upstream's, for a head it then pretrains at scale. "fan_in":
    N(0, 1 / in_dim), for a head trained from scratch on a benchmark's few demonstrations:
    with 0.02 in every layer of the action encoder and decoder the noisy-action path is so
    weak that thousands of steps learn only the conditional mean of the action and each
    sampled chunk keeps most of its initial noise (BENCHMARKS.md, "the action head never
    learnt to denoise"). A released checkpoint overwrites either."""
    if init == "gr00t":
        return 0.02
    if init == "fan_in":
        return in_dim ** -0.5
    raise ValueError(f"head.projector_init: expected one of {PROJECTOR_INITS}, got {init!r}")


class CategorySpecificLinear(nn.Module):
    """One weight matrix per embodiment, stored as W[E, in, out] and b[E, out] (GR00T layout)."""

    def __init__(self, num_categories: int, in_dim: int, out_dim: int,
                 init: str = "gr00t") -> None:
        super().__init__()
        self.W = nn.Parameter(projector_std(init, in_dim)
                              * torch.randn(num_categories, in_dim, out_dim))
        self.b = nn.Parameter(torch.zeros(num_categories, out_dim))

    def forward(self, x: torch.Tensor, cat_ids: torch.Tensor) -> torch.Tensor:
        """x (B, T, in), cat_ids (B,) -> (B, T, out)."""
        if bool((cat_ids == cat_ids[0]).all()):  # one embodiment per batch: plain matmul, and a
            k = int(cat_ids[0])  # backward without the slow scatter of a gathered weight
            return x @ self.W[k] + self.b[k]
        return torch.bmm(x, self.W[cat_ids]) + self.b[cat_ids][:, None]


class CategorySpecificMLP(nn.Module):
    def __init__(self, num_categories: int, in_dim: int, hidden_dim: int, out_dim: int,
                 init: str = "gr00t") -> None:
        super().__init__()
        self.layer1 = CategorySpecificLinear(num_categories, in_dim, hidden_dim, init)
        self.layer2 = CategorySpecificLinear(num_categories, hidden_dim, out_dim, init)

    def forward(self, x: torch.Tensor, cat_ids: torch.Tensor) -> torch.Tensor:
        return self.layer2(F.relu(self.layer1(x, cat_ids)), cat_ids)


class MultiEmbodimentActionEncoder(nn.Module):
    """Noisy actions + sinusoidal timestep -> action tokens: W1, concat with tau, W2, swish, W3."""

    def __init__(self, action_dim: int, width: int, num_embodiments: int,
                 init: str = "gr00t") -> None:
        super().__init__()
        self.width = width
        self.W1 = CategorySpecificLinear(num_embodiments, action_dim, width, init)
        self.W2 = CategorySpecificLinear(num_embodiments, 2 * width, width, init)
        self.W3 = CategorySpecificLinear(num_embodiments, width, width, init)

    def forward(self, actions: torch.Tensor, t_bucket: torch.Tensor,
                cat_ids: torch.Tensor) -> torch.Tensor:
        """actions (B, H, Da), t_bucket (B,) -> (B, H, width)."""
        B, H, _ = actions.shape
        a = self.W1(actions, cat_ids)
        tau = sinusoidal_encoding(t_bucket[:, None].expand(B, H), self.width).to(a.dtype)
        h = F.silu(self.W2(torch.cat([a, tau], dim=-1), cat_ids))
        return self.W3(h, cat_ids)


def mlp(in_dim: int, hidden_dim: int, out_dim: int) -> nn.Sequential:
    """Two-layer GELU MLP used by the tactile region encoders and the predictors."""
    return nn.Sequential(nn.Linear(in_dim, hidden_dim), nn.GELU(), nn.Linear(hidden_dim, out_dim))
