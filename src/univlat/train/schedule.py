"""Learning-rate schedules of the paper (cosine with 5 % warmup for GR00T, warmup + constant for
pi0.5) and the resumable batch samplers (a full shuffle; segment-local for streamed frames)."""

from __future__ import annotations

import math

import numpy as np
from torch.utils.data import Sampler

from univlat.config import OptimConfig
from univlat.data.streaming import RESIDENT_SEGMENTS, SegmentPlan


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

    def epoch_order(self, epoch: int) -> np.ndarray:
        """The window index at every position of the epoch: a permutation of all windows."""
        return np.random.default_rng(self.seed + epoch).permutation(self.n)

    def _index(self, pos: int) -> int:
        epoch, i = divmod(pos, self.n)
        if epoch not in self._perms:
            self._perms = {epoch: self.epoch_order(epoch)}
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


class SegmentBatchSampler(StepBatchSampler):
    """Micro-batch g of rank r, like `StepBatchSampler`, but planned for segment locality: the
    batches a data-loader worker receives (g % workers) come from one stream of segments.

    Global micro-batch B = g * world + r covers epoch positions [B * micro, (B + 1) * micro),
    as in `StepBatchSampler`, so the ranks together read each window once per epoch."""

    def __init__(self, plan: SegmentPlan, micro_batch: int, world: int = 1, rank: int = 0,
                 seed: int = 42, start: int = 0, workers: int = 0,
                 resident: int = RESIDENT_SEGMENTS) -> None:
        if resident < 1:
            raise ValueError(f"resident segments: expected >= 1, got {resident}")
        super().__init__(int(sum(plan.lengths)), micro_batch, world, rank, seed, start)
        self.plan, self.resident, self.workers = plan, resident, max(1, workers)

    def stream_of(self, positions: np.ndarray) -> np.ndarray:
        """The (rank, worker) stream, rank * workers + worker, serving each epoch position."""
        B = positions // self.micro
        return (B % self.world) * self.workers + (B // self.world) % self.workers

    def epoch_order(self, epoch: int) -> np.ndarray:
        """The window index at every position of the epoch: a permutation of all windows."""
        rng = np.random.default_rng([self.seed, epoch])
        firsts, counts, _ = self.plan.segments()
        n_streams = self.world * self.workers
        load = np.zeros(n_streams, dtype=np.int64)
        dealt: list[list[int]] = [[] for _ in range(n_streams)]
        for s in rng.permutation(len(firsts)):  # each to the stream with the fewest windows
            k = int(np.argmin(load))
            dealt[k].append(int(s))
            load[k] += counts[s]
        sequences = []
        for segs in dealt:
            parts = []
            for lo in range(0, len(segs), self.resident):  # `resident` segments at a time
                block = np.concatenate([np.arange(firsts[s], firsts[s] + counts[s])
                                        for s in segs[lo:lo + self.resident]])
                parts.append(rng.permutation(block))
            sequences.append(np.concatenate(parts) if parts else np.zeros(0, np.int64))
        order = np.empty(self.n, dtype=np.int64)
        owner = self.stream_of(np.arange(self.n))
        spill = []  # the streams' windows beyond their share of positions
        free = []  # positions left when a stream has fewer windows than positions
        for k, seq in enumerate(sequences):
            slots = np.flatnonzero(owner == k)
            m = min(len(slots), len(seq))
            order[slots[:m]] = seq[:m]
            spill.append(seq[m:])
            free.append(slots[m:])
        order[np.sort(np.concatenate(free))] = np.concatenate(spill)
        return order
