"""Diffusion Policy's action head (Chi et al. 2023): a conditional 1D temporal U-Net over the
action chunk, DDPM epsilon-prediction training and DDIM sampling.

The U-Net follows Chi et al.'s `ConditionalUnet1D`: residual blocks of two Conv1d + GroupNorm +
Mish, FiLM from [diffusion-step embedding, global conditioning] (per-channel scale and bias
after the first conv), stride-2 downsampling between levels, transposed-conv upsampling with
skip connections, and a final conv back to the action width. Time runs along the conv axis.

Noise schedule: `train_steps` DDPM steps with the squared-cosine betas of Nichol & Dhariwal
(diffusers' "squaredcos_cap_v2", betas capped at 0.999), as Diffusion Policy trains.
Sampling: DDIM (eta = 0) on diffusers' "leading" timestep spacing with the final alpha set to
one, and no clipping of the predicted chunk: out-of-range chunks stay out of range, for the
deployment's validity check to see (as the paper's baseline failed it).
"""

from __future__ import annotations

import itertools
import math

import torch
from torch import nn

from univlat.config import UnetConfig


def squared_cosine_alphas_cumprod(steps: int, max_beta: float = 0.999) -> torch.Tensor:
    """alpha-bar of each DDPM step (steps,), float64: beta_i = min(1 - f((i+1)/N) / f(i/N),
    max_beta) with f(t) = cos((t + 0.008) / 1.008 * pi / 2) ** 2."""

    def f(t: float) -> float:
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    betas = torch.tensor([min(1 - f((i + 1) / steps) / f(i / steps), max_beta)
                          for i in range(steps)], dtype=torch.float64)
    return torch.cumprod(1.0 - betas, dim=0)


def ddim_timesteps(train_steps: int, steps: int) -> list[int]:
    """The DDIM schedule, high noise first: [ (steps-1) r, ..., r, 0 ] with r = N // steps."""
    ratio = train_steps // steps
    return [i * ratio for i in reversed(range(steps))]


def sinusoidal_step_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Chi et al.'s SinusoidalPosEmb: (B,) -> (B, dim), [sin | cos] halves."""
    half = dim // 2
    freqs = torch.exp(torch.arange(half, device=t.device, dtype=torch.float32)
                      * -(math.log(10000.0) / (half - 1)))
    angles = t.float()[:, None] * freqs[None]
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


class Conv1dBlock(nn.Module):
    """Conv1d -> GroupNorm -> Mish on (B, C, T)."""

    def __init__(self, c_in: int, c_out: int, kernel: int, groups: int) -> None:
        super().__init__()
        self.block = nn.Sequential(nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2),
                                   nn.GroupNorm(groups, c_out), nn.Mish())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.block(x)


class ConditionalResidualBlock1D(nn.Module):
    """Two conv blocks; FiLM (scale, bias per channel) from the conditioning after the first."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel: int, groups: int) -> None:
        super().__init__()
        self.blocks = nn.ModuleList([Conv1dBlock(c_in, c_out, kernel, groups),
                                     Conv1dBlock(c_out, c_out, kernel, groups)])
        self.cond_encoder = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.residual_conv = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """x (B, c_in, T), cond (B, cond_dim) -> (B, c_out, T)."""
        out = self.blocks[0](x)
        scale, bias = self.cond_encoder(cond)[..., None].chunk(2, dim=1)  # (B, c_out, 1) each
        out = self.blocks[1](scale * out + bias)
        return out + self.residual_conv(x)


class ConditionalUnet1D(nn.Module):
    """Noisy chunk (B, H, Da), diffusion step (B,), global conditioning (B, C) -> (B, H, Da)."""

    def __init__(self, action_dim: int, global_cond_dim: int, cfg: UnetConfig) -> None:
        super().__init__()
        k, g, dse = cfg.kernel_size, cfg.n_groups, cfg.step_embed_dim
        self.step_embed_dim = dse
        self.diffusion_step_encoder = nn.Sequential(nn.Linear(dse, 4 * dse), nn.Mish(),
                                                    nn.Linear(4 * dse, dse))
        cond_dim = dse + global_cond_dim
        dims = (action_dim, *cfg.down_dims)
        in_out = list(itertools.pairwise(dims))
        self.down_modules = nn.ModuleList()
        for i, (c_in, c_out) in enumerate(in_out):
            last = i == len(in_out) - 1
            self.down_modules.append(nn.ModuleList([
                ConditionalResidualBlock1D(c_in, c_out, cond_dim, k, g),
                ConditionalResidualBlock1D(c_out, c_out, cond_dim, k, g),
                nn.Conv1d(c_out, c_out, 3, stride=2, padding=1) if not last else nn.Identity(),
            ]))
        mid = dims[-1]
        self.mid_modules = nn.ModuleList([ConditionalResidualBlock1D(mid, mid, cond_dim, k, g)
                                          for _ in range(2)])
        self.up_modules = nn.ModuleList()
        for c_in, c_out in reversed(in_out[1:]):  # every up level doubles the length again
            self.up_modules.append(nn.ModuleList([
                ConditionalResidualBlock1D(2 * c_out, c_in, cond_dim, k, g),
                ConditionalResidualBlock1D(c_in, c_in, cond_dim, k, g),
                nn.ConvTranspose1d(c_in, c_in, 4, stride=2, padding=1),
            ]))
        start = cfg.down_dims[0]
        self.final_conv = nn.Sequential(Conv1dBlock(start, start, k, g),
                                        nn.Conv1d(start, action_dim, 1))

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor,
                global_cond: torch.Tensor) -> torch.Tensor:
        x = sample.transpose(1, 2)  # (B, Da, H): time along the conv axis
        temb = self.diffusion_step_encoder(
            sinusoidal_step_embedding(timestep, self.step_embed_dim).to(global_cond.dtype))
        cond = torch.cat([temb, global_cond], dim=-1)  # (B, cond_dim)
        skips = []
        for block1, block2, down in self.down_modules:
            x = block2(block1(x, cond), cond)
            skips.append(x)
            x = down(x)
        for block in self.mid_modules:
            x = block(x, cond)
        for block1, block2, up in self.up_modules:  # the first level's skip is unused (Chi's)
            x = torch.cat([x, skips.pop()], dim=1)
            x = up(block2(block1(x, cond), cond))
        return self.final_conv(x).transpose(1, 2)


class DiffusionUnetHead(nn.Module):
    """The U-Net and its DDPM schedule: epsilon-prediction loss and the DDIM sampler."""

    def __init__(self, cfg: UnetConfig, action_dim: int, global_cond_dim: int) -> None:
        super().__init__()
        self.cfg = cfg
        self.unet = ConditionalUnet1D(action_dim, global_cond_dim, cfg)
        # derived from the config, so not part of a checkpoint
        self.register_buffer("alphas_cumprod",
                             squared_cosine_alphas_cumprod(cfg.train_steps).float(),
                             persistent=False)

    def loss(self, action: torch.Tensor, cond: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Masked MSE between the predicted and the true noise: action (B, H, Da) normalised,
        cond (B, C), mask (B, H, Da) float, 1 = counts."""
        B = action.shape[0]
        noise = torch.randn_like(action)
        t = torch.randint(0, self.cfg.train_steps, (B,), device=action.device)
        a = self.alphas_cumprod[t][:, None, None]
        noisy = a.sqrt() * action + (1 - a).sqrt() * noise  # q(x_t | x_0)
        se = (self.unet(noisy, t, cond).float() - noise) ** 2
        return (se * mask).sum() / mask.sum().clamp_min(1.0)

    @torch.no_grad()
    def sample(self, cond: torch.Tensor, horizon: int, action_dim: int, steps: int | None = None,
               generator: torch.Generator | None = None) -> torch.Tensor:
        """DDIM (eta = 0) from Gaussian noise: (B, horizon, action_dim), unclipped."""
        steps = steps or self.cfg.inference_steps
        if not 1 <= steps <= self.cfg.train_steps:
            raise ValueError(f"num_steps: expected 1..{self.cfg.train_steps} (head.unet."
                             f"train_steps), got {steps}")
        B = cond.shape[0]
        x = torch.randn(B, horizon, action_dim, device=cond.device, generator=generator)
        ts = ddim_timesteps(self.cfg.train_steps, steps)
        ac = self.alphas_cumprod
        for i, t in enumerate(ts):
            a_t = ac[t]
            a_prev = ac[ts[i + 1]] if i + 1 < len(ts) else torch.ones_like(a_t)
            eps = self.unet(x, torch.full((B,), t, device=x.device), cond).float()
            x0 = (x - (1 - a_t).sqrt() * eps) / a_t.sqrt()
            x = a_prev.sqrt() * x0 + (1 - a_prev).sqrt() * eps
        return x

