"""pi0.5's action expert: a Gemma (300M in the release) whose every RMSNorm is adaptive in the
flow time, attending in every layer to the PaliGemma prefix's keys and values.

Module and key names follow the release (`gemma_expert.model.layers.N.self_attn.q_proj`,
`...input_layernorm.dense`, `model.norm.dense`), so its tensors load one to one. The expert's
LM head and token embedding exist upstream but are never used; they are not built here.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from univlat.config import GemmaShape
from univlat.model.pi05.attention import apply_rope, attend


class AdaRMSNorm(nn.Module):
    """RMSNorm with scale, shift and a residual gate from a condition (the time embedding):
    y = x / rms(x) * (1 + scale) + shift; `dense` starts at zero weights, so at initialisation
    it is a plain RMSNorm whose gate is the dense layer's bias."""

    def __init__(self, dim: int, cond_dim: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.eps = eps
        self.dense = nn.Linear(cond_dim, 3 * dim)
        nn.init.zeros_(self.dense.weight)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x (B, N, dim), cond (B, cond_dim) -> normalised x and the gate (B, 1, dim)."""
        var = x.float().pow(2).mean(-1, keepdim=True)
        normed = x * torch.rsqrt(var + self.eps)  # float32
        scale, shift, gate = self.dense(cond)[:, None].chunk(3, dim=-1)
        normed = normed * (1 + scale.float()) + shift.float()
        return normed.to(x.dtype), gate.to(x.dtype)


class ExpertAttention(nn.Module):
    def __init__(self, shape: GemmaShape) -> None:
        super().__init__()
        w, h, kv, d = shape.width, shape.num_heads, shape.num_kv_heads, shape.head_dim
        self.heads, self.kv_heads, self.head_dim = h, kv, d
        self.q_proj = nn.Linear(w, h * d, bias=False)
        self.k_proj = nn.Linear(w, kv * d, bias=False)
        self.v_proj = nn.Linear(w, kv * d, bias=False)
        self.o_proj = nn.Linear(h * d, w, bias=False)

    def qkv(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(B, N, W) -> q (B, H, N, D), k and v (B, KV, N, D)."""
        B, N, _ = x.shape
        q = self.q_proj(x).view(B, N, self.heads, self.head_dim).transpose(1, 2)
        k = self.k_proj(x).view(B, N, self.kv_heads, self.head_dim).transpose(1, 2)
        v = self.v_proj(x).view(B, N, self.kv_heads, self.head_dim).transpose(1, 2)
        return q, k, v


class GemmaMLP(nn.Module):
    def __init__(self, width: int, mlp_dim: int) -> None:
        super().__init__()
        self.gate_proj = nn.Linear(width, mlp_dim, bias=False)
        self.up_proj = nn.Linear(width, mlp_dim, bias=False)
        self.down_proj = nn.Linear(mlp_dim, width, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.down_proj(F.gelu(self.gate_proj(x), approximate="tanh") * self.up_proj(x))


class ExpertLayer(nn.Module):
    def __init__(self, shape: GemmaShape, eps: float) -> None:
        super().__init__()
        self.self_attn = ExpertAttention(shape)
        self.mlp = GemmaMLP(shape.width, shape.mlp_dim)
        self.input_layernorm = AdaRMSNorm(shape.width, shape.width, eps)
        self.post_attention_layernorm = AdaRMSNorm(shape.width, shape.width, eps)


class ExpertModel(nn.Module):
    def __init__(self, shape: GemmaShape, eps: float) -> None:
        super().__init__()
        self.layers = nn.ModuleList(ExpertLayer(shape, eps) for _ in range(shape.depth))
        self.norm = AdaRMSNorm(shape.width, shape.width, eps)


class GemmaExpert(nn.Module):
    """`gemma_expert`: the suffix's transformer. `forward` runs it over the suffix tokens with
    the prefix's per-layer keys and values (one joint attention per layer)."""

    def __init__(self, shape: GemmaShape, eps: float = 1e-6) -> None:
        super().__init__()
        self.shape = shape
        self.model = ExpertModel(shape, eps)

    def forward(self, x: torch.Tensor, cond: torch.Tensor,
                prefix_kv: list[tuple[torch.Tensor, torch.Tensor]], allowed: torch.Tensor,
                rope: tuple[torch.Tensor, torch.Tensor],
                key_weight: torch.Tensor | None = None) -> torch.Tensor:
        """x (B, S, W) suffix embeddings; cond (B, W) the time condition; prefix_kv per layer
        (k, v) (B, KV, P, D), rotary applied; allowed (B, S, P + S) bool; rope (cos, sin) of
        the suffix positions (B, S, D); key_weight (B, P + S) optional attention weights per
        key. Returns the final-normed suffix (B, S, W)."""
        cos, sin = rope
        for layer, (pk, pv) in zip(self.model.layers, prefix_kv, strict=True):
            h, gate = layer.input_layernorm(x, cond)
            q, k, v = layer.self_attn.qkv(h)
            q, k = apply_rope(q, cos, sin), apply_rope(k, cos, sin)
            k = torch.cat([pk.to(k.dtype), k], dim=2)
            v = torch.cat([pv.to(v.dtype), v], dim=2)
            out = attend(q, k, v, allowed, key_weight)
            x = x + layer.self_attn.o_proj(out.to(layer.self_attn.o_proj.weight.dtype)) * gate
            h, gate = layer.post_attention_layernorm(x, cond)
            x = x + layer.mlp(h) * gate
        return self.model.norm(x, cond)[0]
