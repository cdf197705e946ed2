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
        init = cfg.projector_init
        self.state_encoder = CategorySpecificMLP(E, cfg.max_state_dim * cfg.state_history_length,
                                                 cfg.hidden_size, W, init)
        self.action_encoder = MultiEmbodimentActionEncoder(cfg.max_action_dim, W, E, init)
        self.action_decoder = CategorySpecificMLP(E, cfg.output_dim, cfg.hidden_size,
                                                  cfg.max_action_dim, init)
        if cfg.add_pos_embed:  # a released checkpoint overwrites either init
            # N(0, 1), PyTorch's default, which every from-scratch result in BENCHMARKS.md was
            # trained with; with upstream's projector init, upstream's N(0, 0.02) as well
            self.position_embedding = nn.Embedding(cfg.max_seq_len, W)
            if init == "gr00t":
                nn.init.normal_(self.position_embedding.weight, std=0.02)
        self.vlln = nn.LayerNorm(cfg.backbone_embedding_dim) if cfg.use_vlln else nn.Identity()
        self.vl_self_attention = (VLSelfAttention(cfg) if cfg.vl_self_attention_layers > 0
                                  else nn.Identity())
        self.model = DiT(cfg)

    @property
    def dtype(self) -> torch.dtype:
        return self.action_decoder.layer1.W.dtype

    # -- pieces the policy composes --------------------------------------------------------------
    def process_vl(self, features: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        x = self.vlln(features.to(self.dtype))
        if isinstance(self.vl_self_attention, VLSelfAttention):
            x = self.vl_self_attention(x, mask)
        return x

    def encode_state(self, state: torch.Tensor, embodiment: torch.Tensor) -> torch.Tensor:
        """state (B, max_state_dim) or (B, T, max_state_dim) -> (B, 1, W): a history of T
        states is flattened into one token, as upstream's `state_history_length`."""
        x = state[:, None] if state.ndim == 2 else state
        return self.state_encoder(x.reshape(x.shape[0], 1, -1).to(self.dtype), embodiment)

    def drop_state(self, state_tok: torch.Tensor) -> torch.Tensor:
        """Training-time state dropout: each sample's state token zeroed with probability
        `state_dropout_prob` (upstream N1.7: the encoded features times 0, no mask token)."""
        p = self.cfg.state_dropout_prob
        if not self.training or p <= 0:
            return state_tok
        drop = torch.rand(state_tok.shape[0], device=state_tok.device) < p
        return state_tok * (1 - drop[:, None, None].to(state_tok.dtype))

    def sample_time(self, batch_size: int, device: torch.device) -> torch.Tensor:
        beta = torch.distributions.Beta(torch.tensor(self.cfg.noise_beta_alpha),
                                        torch.tensor(self.cfg.noise_beta_beta))
        u = beta.sample((batch_size,)).to(device)
        return (1.0 - u) * self.cfg.noise_s  # (B,) in [0, s)

    def time_bucket(self, t: torch.Tensor) -> torch.Tensor:
        return (t * self.cfg.num_timestep_buckets).long()

    def inference_bucket(self, step: int, steps: int, batch_size: int, device: torch.device
                         ) -> torch.Tensor:
        """The bucket of Euler step `step`, computed in Python floats as upstream does
        (int(i / N * 1000); float32 would give 699 for 0.7)."""
        bucket = int(step / float(steps) * self.cfg.num_timestep_buckets)
        return torch.full((batch_size,), bucket, dtype=torch.long, device=device)

    def run_trunk(self, noisy_actions: torch.Tensor, bucket: torch.Tensor, prefix: torch.Tensor,
                  vl: torch.Tensor, vl_mask: torch.Tensor, image_mask: torch.Tensor | None,
                  embodiment: torch.Tensor, action_valid: torch.Tensor | None = None,
                  kv_cache: dict | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """noisy_actions (B, H, Da), bucket (B,) long timestep buckets (`time_bucket` of t),
        prefix (B, L0, W) = [state, tactile...], action_valid (B, H) bool or None (with
        `strict_action_padding`, padded steps are hidden from self-attention).

        Returns velocity (B, H, Da) and the full trunk output (B, L0 + H, output_dim).
        """
        act = self.action_encoder(noisy_actions.to(self.dtype), bucket, embodiment)
        H = act.shape[1]
        if self.cfg.add_pos_embed:  # positions on action tokens only
            act = act + self.position_embedding.weight[:H][None]
        token_mask = None
        if action_valid is not None:
            prefix_valid = torch.ones(prefix.shape[:2], dtype=torch.bool, device=prefix.device)
            token_mask = torch.cat([prefix_valid, action_valid], dim=1)
        out = self.model(torch.cat([prefix.to(act.dtype), act], dim=1), bucket, vl, vl_mask,
                         image_mask, token_mask, kv_cache)
        velocity = self.action_decoder(out[:, -H:], embodiment)
        return velocity, out
