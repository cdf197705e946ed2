"""Real-time chunking (Black, Galliker, Levine 2025): inpaint a new chunk onto the old one.

While a chunk is being predicted the robot keeps executing the previous one, so the first `d`
steps of the new chunk are already decided, and the overlap after them should continue the old
plan rather than jump. RTC guides every Euler step of the flow toward the previous actions Y:
with the one-step estimate A1 = x + (1 - t) v(x, t), the velocity gets

    v += min(beta, (1 - t) / (t r^2)) * J^T (W * (Y - A1)),  r^2 = (1 - t)^2 / (t^2 + (1 - t)^2)

where J = dA1/dx (a vector-Jacobian product, one backward pass per step) and W weights steps:
1 for the d frozen ones, an exponential ramp down to 0 over the overlap, 0 for the last `s`
steps (GR00T's time convention, t = 1 is data).
"""

from __future__ import annotations

import math

import torch


def prefix_weights(horizon: int, delay: int, execute: int) -> torch.Tensor:
    """(H,) soft-mask weights: 1 on [0, d), exponential decay on [d, H - s), 0 on [H - s, H)."""
    if not 0 <= delay <= horizon or not 0 <= execute <= horizon - delay:
        raise ValueError(f"rtc: need 0 <= delay ({delay}) and delay + execute ({execute}) <= "
                         f"horizon ({horizon})")
    i = torch.arange(horizon, dtype=torch.float32)
    free_from = horizon - execute
    c = (free_from - i) / max(free_from - delay + 1, 1)
    ramp = c * (torch.exp(c) - 1) / (math.e - 1)
    w = torch.where(i < delay, torch.ones_like(i), ramp)
    return torch.where(i >= free_from, torch.zeros_like(i), w).clamp(0, 1)


def guidance_scale(t: float, max_guidance: float) -> float:
    if t <= 0:
        return max_guidance
    r2 = (1 - t) ** 2 / (t**2 + (1 - t) ** 2)
    return min(max_guidance, (1 - t) / (t * r2)) if r2 > 0 else 0.0


def guided_velocity(velocity_fn, x: torch.Tensor, t: float, target: torch.Tensor,
                    weights: torch.Tensor, max_guidance: float = 5.0) -> torch.Tensor:
    """velocity_fn(x) -> v (B, H, D); target (B, H, D) previous actions; weights (B, H) or
    (B, H, D) (zero on dimensions that must not be guided)."""
    x = x.detach().requires_grad_(True)
    with torch.enable_grad():
        v = velocity_fn(x)
        a1 = x + (1 - t) * v
        w = weights[..., None] if weights.ndim == a1.ndim - 1 else weights
        error = (target - a1) * w
        (grad,) = torch.autograd.grad(a1, x, grad_outputs=error)
    return v.detach() + guidance_scale(t, max_guidance) * grad
