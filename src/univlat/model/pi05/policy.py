"""Uni-VLaT on pi0.5: the frozen PaliGemma prefix, the Gemma action expert, touch in the
expert's own 1024-wide space.

The suffix the expert runs over is `[noisy actions (H) | tactile (8) | proprio (1)]`, one
block: every suffix token attends to the real prefix tokens and to the whole suffix; the
prefix never attends to the suffix.

- **Positions.** The actions keep pi0.5's positions (right after the prefix); the inserted
  tokens come after them, so no action token's position moves.
- **Gate.** The expert RMS-normalises every token before attention, so scaling the tactile
  tokens (the DiT's gate) would be undone. Here the learned scalar gate g scales the attention
  every suffix query pays to the 9 inserted tokens (then the row is renormalised): g = 0 is
  exactly the released pi0.5, and the small initial g keeps its behaviour at step 0.
- **Proprio.** pi0.5 has no state encoder (the state is text in the prompt). The tactile
  variants add one proprio token from a new MLP (state -> 1024 -> 1024, pi0's `state_proj`
  idea); it is the online encoder the proprio EMA teacher copies. `no_tactile` adds nothing:
  it is pi0.5 as released.
- **Context.** The post-expert tactile tokens are mean-pooled into the 1024-d context of the
  three predictors; the visual target is the frozen prefix's image embedding (2048-d).

Flow time follows pi0.5: t = 1 is noise, x_t = t * noise + (1 - t) * actions, the expert
predicts u = noise - actions, 10 Euler steps from t = 1 with the prefix's keys and values
computed once per chunk.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from univlat.config import ConfigError, PolicyConfig
from univlat.model.layers import mlp
from univlat.model.pi05.attention import rope_cos_sin
from univlat.model.pi05.expert import GemmaExpert
from univlat.model.pi05.paligemma import PaliGemmaBackbone, PrefixOutput
from univlat.model.policy import TactileAnchoredPrediction, TactileAux
from univlat.model.rtc import guided_velocity
from univlat.model.tactile import TactilePathway


def time_embedding(t: torch.Tensor, dim: int, min_period: float, max_period: float
                   ) -> torch.Tensor:
    """(B,) flow times -> (B, dim): [sin, cos] of t * 2 pi / period over log-spaced periods,
    computed in float64 and returned in float32 (openpi's sinusoidal embedding)."""
    if dim % 2:
        raise ValueError(f"time embedding width must be even, got {dim}")
    dtype = torch.float64 if t.device.type != "mps" else torch.float32
    fraction = torch.linspace(0.0, 1.0, dim // 2, dtype=dtype, device=t.device)
    period = min_period * (max_period / min_period) ** fraction
    x = (1.0 / period * 2 * math.pi)[None, :] * t[:, None]
    return torch.cat([torch.sin(x), torch.cos(x)], dim=1).float()


class ExpertTouchTokens(TactilePathway):
    """The tactile pathway at the expert's width plus the proprio token's encoder; the tokens
    leave ungated (the gate acts on the expert's attention instead)."""

    def __init__(self, cfg: PolicyConfig) -> None:
        W = cfg.token_width
        super().__init__(cfg.tactile, W)
        self.state_encoder = mlp(cfg.state_dim, W, W)

    def forward(self, tactile: torch.Tensor, history_valid: torch.Tensor | None,
                state: torch.Tensor) -> torch.Tensor:
        """tactile (B, T, F), state (B, Ds) -> (B, N + 1, W): tactile tokens, then proprio."""
        tokens = self.temporal(self.spatial(tactile), history_valid)
        return torch.cat([tokens, self.state_encoder(state)[:, None].to(tokens.dtype)], dim=1)


class Pi05ActionExpert(nn.Module):
    """pi0.5's suffix side, named as in the release: the Gemma expert, the action in/out
    projections and the time MLP that conditions every adaptive norm."""

    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__()
        p, W, Da = cfg.pi05, cfg.pi05.expert.width, cfg.head.max_action_dim
        self.gemma_expert = GemmaExpert(p.expert, p.rms_norm_eps)
        self.action_in_proj = nn.Linear(Da, W)
        self.action_out_proj = nn.Linear(W, Da)
        self.time_mlp_in = nn.Linear(W, W)
        self.time_mlp_out = nn.Linear(W, W)

    def condition(self, t: torch.Tensor, min_period: float, max_period: float) -> torch.Tensor:
        """(B,) flow time -> (B, W) adaRMS condition."""
        emb = time_embedding(t, self.time_mlp_in.in_features, min_period, max_period)
        return F.silu(self.time_mlp_out(F.silu(self.time_mlp_in(emb.to(
            self.time_mlp_in.weight.dtype)))))


class Pi05Policy(TactileAnchoredPrediction, nn.Module):
    """pi0.5 with the paper's tactile adaptation; `forward` gives the losses, `predict_chunk`
    the actions (same interface as `UniVLaTPolicy`)."""

    def __init__(self, cfg: PolicyConfig, backbone: PaliGemmaBackbone,
                 inference_only: bool = False,
                 action_expert: Pi05ActionExpert | None = None) -> None:
        super().__init__()
        self.cfg = cfg.validate()
        if cfg.head.kind != "pi05_expert":
            raise ConfigError(f"Pi05Policy needs head.kind='pi05_expert', got {cfg.head.kind!r}")
        self.inference_only = inference_only
        self.backbone = backbone
        self.action_expert = action_expert or Pi05ActionExpert(cfg)
        self.tactile = ExpertTouchTokens(cfg) if cfg.use_tactile else None
        self.tactile_aux = None
        if cfg.prediction.modalities and not inference_only:
            W = cfg.token_width
            context_dim = {"post_dit": W, "pre_dit": W,
                           "multimodal_input": W + W + cfg.pi05.vlm.width}[cfg.prediction.context]
            self.tactile_aux = TactileAux(
                cfg, context_dim, self.tactile.spatial if self.tactile is not None else None,
                self.tactile.state_encoder if self.tactile is not None else None,
                backbone.visual_latent_dim)

    # -- the proprio teacher follows the proprio token's encoder ---------------------------------
    @property
    def _proprio_online(self) -> nn.Module:
        return self.tactile.state_encoder

    def _proprio_latent(self, encoder: nn.Module, states: torch.Tensor, pre: dict
                        ) -> torch.Tensor:
        return encoder(states.float())

    @property
    def device(self) -> torch.device:
        return self.action_expert.action_out_proj.weight.device

    @property
    def num_inserted(self) -> int:
        return self.cfg.tactile.num_tokens + 1 if self.tactile is not None else 0

    # -- the prefix and the inserted tokens ------------------------------------------------------
    def _prefix(self, batch: dict, device: torch.device) -> dict:
        state = batch["state"].to(device).float()
        if state.shape[-1] != self.cfg.state_dim:
            raise ValueError(f"state: expected last dimension {self.cfg.state_dim}, got shape "
                             f"{tuple(state.shape)}")
        vlo: PrefixOutput = self.backbone({**batch, "state": state})
        inserted = None
        if self.tactile is not None:
            tactile = batch["tactile"].to(device).float()
            hist_pad = batch.get("tactile_history_is_pad")
            valid = None if hist_pad is None else ~hist_pad.to(device).bool()
            inserted = self.tactile(tactile, valid, state)  # (B, N + 1, W)
        return {"vlo": vlo, "state": state, "inserted": inserted,
                "tactile_tok": None if inserted is None else inserted[:, :-1]}

    def _suffix(self, pre: dict, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Noisy actions (B, H, Da) at times t (B,) -> the expert's suffix output (B, S, W)."""
        ex, p = self.action_expert, self.cfg.pi05
        vlo: PrefixOutput = pre["vlo"]
        dtype = ex.action_in_proj.weight.dtype
        tokens = ex.action_in_proj(x_t.to(dtype))  # (B, H, W)
        B = tokens.shape[0]
        if pre["inserted"] is not None:
            tokens = torch.cat([tokens, pre["inserted"].to(tokens.dtype)], dim=1)
        S = tokens.shape[1]
        cond = ex.condition(t, p.min_period, p.max_period)
        start = vlo.pad.sum(-1, keepdim=True)  # (B, 1) real prefix tokens
        positions = start + torch.arange(S, device=tokens.device)[None]
        allowed = torch.cat([vlo.pad[:, None].expand(B, S, -1),
                             torch.ones(B, S, S, dtype=torch.bool, device=tokens.device)], dim=2)
        weight = None
        if self.tactile is not None:
            # an attention-mass scale >= 0; at exactly 0 the gradient still opens it
            g = self.tactile.gate.clamp_min(0.0).float()
            weight = torch.ones(B, allowed.shape[-1], device=tokens.device)
            weight = torch.cat([weight[:, :-self.num_inserted],
                                g.expand(B, self.num_inserted)], dim=1)
        rope = rope_cos_sin(positions, p.expert.head_dim, p.rope_theta, tokens.dtype)
        return ex.gemma_expert(tokens, cond, vlo.kv, allowed, rope, weight)

    def _velocity(self, pre: dict, x_t: torch.Tensor, t: torch.Tensor
                  ) -> tuple[torch.Tensor, torch.Tensor]:
        out = self._suffix(pre, x_t, t)
        H = self.cfg.head.action_horizon
        v = self.action_expert.action_out_proj(out[:, :H].to(
            self.action_expert.action_out_proj.weight.dtype)).float()
        return v, out

    # -- training --------------------------------------------------------------------------------
    def sample_time(self, B: int, device: torch.device) -> torch.Tensor:
        p = self.cfg.pi05
        beta = torch.distributions.Beta(torch.tensor(p.time_beta_alpha, dtype=torch.float32),
                                        torch.tensor(p.time_beta_beta, dtype=torch.float32))
        return (beta.sample((B,)) * p.time_scale + p.time_offset).to(device, torch.float32)

    def forward(self, batch: dict, monitors: bool = False, noise: torch.Tensor | None = None,
                time: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Losses for one batch. `noise` (B, H, max_action_dim) and `time` (B,) may be given
        (parity checks); otherwise drawn as upstream does, noise first."""
        self._check_batch(batch, training=True)
        device = self.device
        H, Da, Dmax = self.cfg.head.action_horizon, self.cfg.action_dim, \
            self.cfg.head.max_action_dim
        action = batch["action"].to(device).float()
        if action.shape[1:] != (H, Da):
            raise ValueError(f"action: expected shape (B, {H}, {Da}), got {tuple(action.shape)}")
        B = action.shape[0]
        pre = self._prefix(batch, device)
        step_valid, dim_valid = self._action_masks(batch, B, device)
        mask = (step_valid[:, :, None] & dim_valid[:, None, :]).float()  # (B, H, Dmax)
        action = F.pad(action, (0, Dmax - Da)) * dim_valid[:, None, :]
        if noise is None:
            noise = torch.normal(0.0, 1.0, size=action.shape, dtype=torch.float32,
                                 device=device)
        if time is None:
            time = self.sample_time(B, device)
        noise, time = noise.to(device).float(), time.to(device).float()
        x_t = time[:, None, None] * noise + (1 - time[:, None, None]) * action
        velocity, out = self._velocity(pre, x_t, time)
        se = (velocity - (noise - action)) ** 2
        action_loss = (se * mask).sum() / mask.sum().clamp_min(1.0)
        return self._total_losses(action_loss, batch, pre, out, monitors)

    def _context(self, pre: dict, out: torch.Tensor) -> torch.Tensor:
        ctx = self.cfg.prediction.context
        H, n = self.cfg.head.action_horizon, self.cfg.tactile.num_tokens
        if ctx == "post_dit":  # c_t: mean of the post-expert tactile tokens
            return out[:, H:H + n].float().mean(dim=1)
        if ctx == "pre_dit":
            return pre["tactile_tok"].float().mean(dim=1)
        vlo: PrefixOutput = pre["vlo"]
        w = vlo.pad.float()[..., None]
        vl_mean = (vlo.features.float() * w).sum(1) / w.sum(1).clamp_min(1.0)
        inserted = pre["inserted"].float()
        return torch.cat([inserted[:, :-1].mean(dim=1), inserted[:, -1], vl_mean], dim=-1)

    # -- deployment ------------------------------------------------------------------------------
    @torch.no_grad()
    def predict_chunk(self, batch: dict, num_steps: int | None = None,
                      generator: torch.Generator | None = None,
                      inpaint: tuple[torch.Tensor, torch.Tensor] | None = None,
                      max_guidance: float = 5.0, noise: torch.Tensor | None = None
                      ) -> torch.Tensor:
        """Integrate from noise (t = 1) to actions (t = 0): normalised actions (B, H, Da).

        The prefix (and the inserted tokens) are computed once; each step runs the expert on
        the suffix. `inpaint` is real-time chunking guidance, as for the DiT policy."""
        self._check_batch(batch, training=False)
        device = self.device
        pre = self._prefix(batch, device)
        B = pre["state"].shape[0]
        H, Dmax, Da = self.cfg.head.action_horizon, self.cfg.head.max_action_dim, \
            self.cfg.action_dim
        steps = num_steps or self.cfg.head.num_inference_steps
        if noise is None:
            noise = torch.normal(0.0, 1.0, size=(B, H, Dmax), generator=generator,
                                 dtype=torch.float32, device=device)
        x = noise.to(device).float()
        if inpaint is not None:
            target = torch.zeros(B, H, Dmax, device=device)
            target[..., :Da] = inpaint[0].to(device)
            dims = torch.zeros(Dmax, device=device)
            dims[:Da] = 1.0
            weights = inpaint[1].to(device)[..., None] * dims
        dt = -1.0 / steps
        for i in range(steps):
            t = torch.tensor(1.0 + i * dt, dtype=torch.float32, device=device).expand(B)
            if inpaint is None:
                v = self._velocity(pre, x, t)[0]
            else:  # the guidance works in data-ward time (0 = noise, 1 = data), as the DiT's

                def toward_data(x_: torch.Tensor, t=t) -> torch.Tensor:
                    return -self._velocity(pre, x_, t)[0]

                v = -guided_velocity(toward_data, x, i / steps, target, weights, max_guidance)
            x = x + dt * v
        return x[..., :Da]
