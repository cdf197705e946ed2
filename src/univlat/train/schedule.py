"""Learning-rate schedules of the paper (cosine with 5 % warmup for GR00T, warmup + constant for
pi0.5) and the resumable batch sampler."""

from __future__ import annotations

import math

import numpy as np
from torch.utils.data import Sampler

from univlat.config import OptimConfig


def warmup_steps(cfg: OptimConfig, total_steps: int) -> int:
    return cfg.warmup_steps if cfg.warmup_steps > 0 else round(cfg.warmup_ratio * total_steps)


def lr_factor(step: int, cfg: OptimConfig, total_steps: int) -> float:
    """Multiplier of the peak lr at optimiser step `step` (0-based)."""
    w = warmup_steps(cfg, total_steps)
    if step < w:
        return (step + 1) / (w + 1)
    if cfg.schedule == "constant":
        return 1.0
    progress = (step - w) / max(1, total_steps - w)
    return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


class StepBatchSampler(Sampler[list[int]]):
    """Deterministic, resumable micro-batches: micro-batch g of rank r is a pure function of
    (seed, g, r), so resuming at step s replays exactly what an uninterrupted run would see."""

    def __init__(self, n: int, micro_batch: int, world: int = 1, rank: int = 0, seed: int = 42,
                 start: int = 0) -> None:
        if micro_batch < 1:
            raise ValueError(f"micro batch size must be >= 1, got {micro_batch}")
        self.n, self.micro, self.world, self.rank = n, micro_batch, world, rank
        self.seed, self.start = seed, start
        self._perms: dict[int, np.ndarray] = {}

    def _index(self, pos: int) -> int:
        epoch, i = divmod(pos, self.n)
        if epoch not in self._perms:
            self._perms = {epoch: np.random.default_rng(self.seed + epoch).permutation(self.n)}
        return int(self._perms[epoch][i])

    def batch(self, g: int) -> list[int]:
        base = (g * self.world + self.rank) * self.micro
        return [self._index(base + j) for j in range(self.micro)]

    def __iter__(self):
        g = self.start
        while True:
            yield self.batch(g)
            g += 1

    def __len__(self) -> int:  # infinite stream; a DataLoader only needs a number
        return 2**31 - 1
