"""Flow-matching action head with GR00T's module names; tactile tokens sit between state and
action tokens.

Time convention (GR00T's, kept so released weights stay meaningful): t = 1 is data,
x_t = (1 - t) * noise + t * action, velocity target = action - noise, t = (1 - u) * s with
u ~ Beta(1.5, 1) and s = 0.999; inference integrates from noise with Euler steps t_i = i / N.
"""

from __future__ import annotations

import torch
from torch import nn

from univlat.config import ActionHeadConfig
from univlat.model.dit import DiT, VLSelfAttention
from univlat.model.layers import CategorySpecificMLP, MultiEmbodimentActionEncoder


class FlowMatchingActionHead(nn.Module):
    def __init__(self, cfg: ActionHeadConfig) -> None:
        super().__init__()
        self.cfg = cfg
        W = cfg.width
        if cfg.input_embedding_dim != W:
            raise ValueError(f"head.num_heads x head.head_dim = {W} must equal "
                             f"head.input_embedding_dim = {cfg.input_embedding_dim}")
        E = cfg.num_embodiments
        self.state_encoder = CategorySpecificMLP(E, cfg.max_state_dim, cfg.hidden_size, W)
        self.action_encoder = MultiEmbodimentActionEncoder(cfg.max_action_dim, W, E)
        self.action_decoder = CategorySpecificMLP(E, cfg.output_dim, cfg.hidden_size,
                                                  cfg.max_action_dim)
        self.position_embedding = nn.Embedding(cfg.max_seq_len, W)
        self.vlln = nn.LayerNorm(cfg.backbone_embedding_dim)
        self.vl_self_attention = (VLSelfAttention(cfg) if cfg.vl_self_attention_layers > 0
                                  else nn.Identity())
        self.model = DiT(cfg)

    # -- pieces the policy composes --------------------------------------------------------------
    def process_vl(self, features: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        x = self.vlln(features)
        if isinstance(self.vl_self_attention, VLSelfAttention):
            x = self.vl_self_attention(x, mask)
        return x

    def encode_state(self, state: torch.Tensor, embodiment: torch.Tensor) -> torch.Tensor:
        """state (B, max_state_dim) or (B, T, max_state_dim) -> (B, 1 or T, W)."""
        x = state[:, None] if state.ndim == 2 else state
        return self.state_encoder(x, embodiment)

    def sample_time(self, batch_size: int, device: torch.device) -> torch.Tensor:
        beta = torch.distributions.Beta(torch.tensor(self.cfg.noise_beta_alpha),
                                        torch.tensor(self.cfg.noise_beta_beta))
        u = beta.sample((batch_size,)).to(device)
        return (1.0 - u) * self.cfg.noise_s  # (B,) in [0, s)

    def time_bucket(self, t: torch.Tensor) -> torch.Tensor:
        return (t * self.cfg.num_timestep_buckets).long()

    def run_trunk(self, noisy_actions: torch.Tensor, t: torch.Tensor, prefix: torch.Tensor,
                  vl: torch.Tensor, vl_mask: torch.Tensor, image_mask: torch.Tensor | None,
                  embodiment: torch.Tensor, action_valid: torch.Tensor | None = None,
                  kv_cache: dict | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """noisy_actions (B, H, Da), t (B,), prefix (B, L0, W) = [state, tactile...],
        action_valid (B, H) bool or None (padded steps are hidden from self-attention).

        Returns velocity (B, H, Da) and the full trunk output (B, L0 + H, output_dim).
        """
        bucket = self.time_bucket(t)
        act = self.action_encoder(noisy_actions, bucket, embodiment)
        H = act.shape[1]
        act = act + self.position_embedding.weight[:H][None]  # positions on action tokens only
        token_mask = None
        if action_valid is not None:
            prefix_valid = torch.ones(prefix.shape[:2], dtype=torch.bool, device=prefix.device)
            token_mask = torch.cat([prefix_valid, action_valid], dim=1)
        out = self.model(torch.cat([prefix, act], dim=1), bucket, vl, vl_mask, image_mask,
                         token_mask, kv_cache)
        velocity = self.action_decoder(out[:, -H:], embodiment)
        return velocity, out
