"""The tactile pathway: region MLPs -> learned-query cross-attention -> temporal transformer
-> gate."""

from __future__ import annotations

import torch
from torch import nn

from univlat.config import TactileConfig
from univlat.model.layers import Attention, TransformerBlock, mlp


class SpatialTactileEncoder(nn.Module):
    """S_t = LN(CrossAttn(Q, R_t, R_t)) with R_t = [E_r(tau_{t,r})]_r, per frame.

    Works on any leading shape: (..., F) preprocessed features -> (..., num_tokens, width).
    """

    def __init__(self, cfg: TactileConfig, width: int) -> None:
        super().__init__()
        self.region_dims = tuple(cfg.region_dims)
        self.region_mlps = nn.ModuleList(
            mlp(d, cfg.region_hidden_dim, width) for d in self.region_dims
        )
        self.queries = nn.Parameter(0.02 * torch.randn(cfg.num_tokens, width))
        self.cross_attn = Attention(width, cfg.num_heads, width // cfg.num_heads)
        self.norm = nn.LayerNorm(width)

    def forward(self, tactile: torch.Tensor) -> torch.Tensor:
        if tactile.shape[-1] != sum(self.region_dims):
            raise ValueError(
                f"tactile: expected last dimension {sum(self.region_dims)} (regions "
                f"{self.region_dims}), got shape {tuple(tactile.shape)}"
            )
        lead = tactile.shape[:-1]
        flat = tactile.reshape(-1, tactile.shape[-1])
        parts = flat.split(self.region_dims, dim=-1)
        regions = torch.stack([enc(x) for enc, x in zip(self.region_mlps, parts, strict=True)],
                              dim=1)  # (N, R, W)
        queries = self.queries[None].expand(flat.shape[0], -1, -1)  # (N, Q, W)
        tokens = self.norm(self.cross_attn(queries, context=regions))
        return tokens.reshape(*lead, *tokens.shape[-2:])


class TemporalTactileEncoder(nn.Module):
    """Z_t = S_t + Proj_out(Transformer(Proj_in(S_{t-3..t}) + time_emb))[t], per token index."""

    def __init__(self, cfg: TactileConfig, width: int) -> None:
        super().__init__()
        d = cfg.temporal_dim
        self.proj_in = nn.Linear(width, d) if d != width else nn.Identity()
        self.proj_out = nn.Linear(d, width) if d != width else nn.Identity()
        self.time_embedding = nn.Parameter(0.02 * torch.randn(cfg.history, d))
        self.layers = nn.ModuleList(
            TransformerBlock(d, cfg.temporal_heads, d // cfg.temporal_heads, ada_norm=False,
                             ff_dim=cfg.temporal_ff_dim)
            for _ in range(cfg.temporal_layers)
        )

    def forward(self, spatial: torch.Tensor, history_valid: torch.Tensor | None = None
                ) -> torch.Tensor:
        """spatial (B, T, N, W); history_valid (B, T) bool (False = frame before the episode)."""
        B, T, N, W = spatial.shape
        if self.time_embedding.shape[0] != T:
            raise ValueError(f"tactile history: expected {self.time_embedding.shape[0]} frames, "
                             f"got {T}")
        x = spatial.permute(0, 2, 1, 3).reshape(B * N, T, W)  # one sequence per token index
        h = self.proj_in(x) + self.time_embedding[None]
        mask = None
        if history_valid is not None:
            mask = history_valid[:, None, :].expand(B, N, T).reshape(B * N, T)
        for layer in self.layers:
            h = layer(h, key_mask=mask)
        out = self.proj_out(h[:, -1]).reshape(B, N, W)
        return spatial[:, -1] + out


class TactilePathway(nn.Module):
    """Tactile history (B, T, F) -> gated tactile tokens (B, N, W) for the DiT trunk."""

    def __init__(self, cfg: TactileConfig, width: int) -> None:
        super().__init__()
        self.spatial = SpatialTactileEncoder(cfg, width)
        self.temporal = TemporalTactileEncoder(cfg, width)
        self.gate = nn.Parameter(torch.tensor(float(cfg.gate_init)))

    def forward(self, tactile: torch.Tensor, history_valid: torch.Tensor | None = None
                ) -> torch.Tensor:
        return self.gate * self.temporal(self.spatial(tactile), history_valid)
