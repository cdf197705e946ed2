"""The DiT trunk: blocks alternate cross-attention to VL features (even index) and
self-attention (odd index)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from univlat.config import ActionHeadConfig
from univlat.model.layers import TimestepEncoder, TransformerBlock


class DiT(nn.Module):
    """AdaLN-conditioned transformer over [state, tactile..., action...] tokens.

    With `alternate_vl_attention` the cross-attention blocks take turns on text tokens
    (block index % 4 == 0) and image tokens (== 2), as GR00T N1.6+'s AlternateVLDiT does.
    """

    def __init__(self, cfg: ActionHeadConfig) -> None:
        super().__init__()
        self.cfg = cfg
        width = cfg.width
        self.timestep_encoder = TimestepEncoder(width)
        self.transformer_blocks = nn.ModuleList(
            TransformerBlock(width, cfg.num_heads, cfg.head_dim,
                             kv_dim=cfg.backbone_embedding_dim if i % 2 == 0 else None,
                             dropout=cfg.dropout, ada_norm=True)
            for i in range(cfg.num_layers)
        )
        self.norm_out = nn.LayerNorm(width, eps=1e-6, elementwise_affine=False)
        self.proj_out_1 = nn.Linear(width, 2 * width)
        self.proj_out_2 = nn.Linear(width, cfg.output_dim)

    def forward(self, tokens: torch.Tensor, t_bucket: torch.Tensor, vl: torch.Tensor,
                vl_mask: torch.Tensor, image_mask: torch.Tensor | None = None,
                token_mask: torch.Tensor | None = None, kv_cache: dict | None = None
                ) -> torch.Tensor:
        """tokens (B, L, W), t_bucket (B,), vl (B, S, Dvl), vl_mask / image_mask (B, S) bool,
        token_mask (B, L) bool: False tokens (padded action steps) are never attended to, so
        they cannot leak into valid ones (GR00T N1.7's strict action padding).

        kv_cache: a dict kept across the denoising steps of one chunk; VL keys and values are
        projected once instead of once per step (the VL features do not change).

        Returns (B, L, output_dim).
        """
        temb = self.timestep_encoder(t_bucket)  # (B, W)
        masks = self._cross_masks(vl_mask, image_mask)
        x = tokens
        for i, block in enumerate(self.transformer_blocks):
            if block.is_cross:
                kv = None
                if kv_cache is not None:
                    if i not in kv_cache:
                        kv_cache[i] = block.attn1.project_kv(vl)
                    kv = kv_cache[i]
                x = block(x, temb, context=vl, key_mask=masks[(i // 2) % 2], kv=kv)
            else:
                x = block(x, temb, key_mask=token_mask)
        shift, scale = self.proj_out_1(F.silu(temb)).chunk(2, dim=-1)  # GR00T order: shift first
        x = self.norm_out(x) * (1 + scale[:, None]) + shift[:, None]
        return self.proj_out_2(x)

    def _cross_masks(self, vl_mask: torch.Tensor,
                     image_mask: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        if not self.cfg.alternate_vl_attention or image_mask is None:
            return vl_mask, vl_mask
        return vl_mask & ~image_mask, vl_mask & image_mask


class VLSelfAttention(nn.Module):
    """Optional self-attention over VL features before the trunk (GR00T's `vl_self_attention`)."""

    def __init__(self, cfg: ActionHeadConfig) -> None:
        super().__init__()
        assert cfg.vl_self_attention_heads * cfg.vl_self_attention_head_dim == \
            cfg.backbone_embedding_dim, "vl_self_attention heads x head_dim must equal VL width"
        self.transformer_blocks = nn.ModuleList(
            TransformerBlock(cfg.backbone_embedding_dim, cfg.vl_self_attention_heads,
                             cfg.vl_self_attention_head_dim, dropout=cfg.dropout, ada_norm=False)
            for _ in range(cfg.vl_self_attention_layers)
        )

    def forward(self, vl: torch.Tensor, vl_mask: torch.Tensor) -> torch.Tensor:
        for block in self.transformer_blocks:
            vl = block(vl, key_mask=vl_mask)
        return vl
