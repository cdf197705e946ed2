"""The attention pieces pi0.5's two transformers share: rotary positions, block masks, and one
attention over the prefix's keys and the suffix's own.

pi0.5 runs the PaliGemma prefix (images, prompt) and the action expert's suffix (noisy actions,
and ours: the tactile and proprio tokens) through one attention per layer. The prefix never
attends to the suffix, so with the VLM frozen its keys and values are computed once per batch
(or chunk) and the suffix attends to them: the same numbers as the joint pass.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

#: openpi's additive value for a masked logit (finite, so a fully masked row stays finite)
MASK_VALUE = -2.3819763e38


def block_mask(pad: torch.Tensor, blocks: torch.Tensor) -> torch.Tensor:
    """Which key each query may attend to, from per-token block starts (big_vision's rule).

    pad (B, N) bool: real tokens; blocks (B, N) int: 1 where a new block starts. A token
    attends to the real tokens whose running block count is <= its own: a block sees itself
    and every block before it. Returns (B, N, N) bool [query, key].
    """
    count = torch.cumsum(blocks, dim=1)
    causal = count[:, None, :] <= count[:, :, None]
    return causal & (pad[:, None, :] & pad[:, :, None])


def rope_cos_sin(positions: torch.Tensor, head_dim: int, theta: float, dtype: torch.dtype
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Gemma's rotary tables for (B, N) positions: (B, N, head_dim) cos and sin, computed in
    float32 and then cast, as transformers does."""
    inv_freq = 1.0 / (theta ** (torch.arange(0, head_dim, 2, dtype=torch.int64,
                                             device=positions.device).float() / head_dim))
    freqs = positions[..., None].float() * inv_freq
    emb = torch.cat((freqs, freqs), dim=-1)
    return emb.cos().to(dtype), emb.sin().to(dtype)


def _rotate_half(x: torch.Tensor) -> torch.Tensor:
    half = x.shape[-1] // 2
    return torch.cat((-x[..., half:], x[..., :half]), dim=-1)


def apply_rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """x (B, heads, N, head_dim); cos, sin (B, N, head_dim)."""
    return x * cos[:, None] + _rotate_half(x) * sin[:, None]


def attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, allowed: torch.Tensor,
           key_weight: torch.Tensor | None = None) -> torch.Tensor:
    """Eager multi-query attention, softmax in float32.

    q (B, H, N, D); k, v (B, KV, S, D) with KV dividing H; allowed (B, N, S) bool. With
    `key_weight` (B, S) >= 0 the attention each query pays to key j is scaled by it and the row
    renormalised (a weight of 0 removes the key exactly). Returns (B, N, H * D).
    """
    B, H, N, D = q.shape
    rep = H // k.shape[1]
    if rep > 1:
        k = k.repeat_interleave(rep, dim=1)
        v = v.repeat_interleave(rep, dim=1)
    logits = torch.matmul(q, k.transpose(2, 3)) * D ** -0.5
    logits = logits + torch.where(allowed[:, None], 0.0, MASK_VALUE).to(logits.dtype)
    probs = F.softmax(logits, dim=-1, dtype=torch.float32)
    if key_weight is not None:
        probs = probs * key_weight[:, None, None, :].float()
        probs = probs / probs.sum(-1, keepdim=True).clamp_min(1e-30)
    out = torch.matmul(probs.to(q.dtype), v)  # (B, H, N, D)
    return out.transpose(1, 2).reshape(B, N, H * D)
