"""Windows over video that is never held whole: episodes are cut into segments of a few dozen
frames, each decoded once per epoch (sequentially, from the keyframe before it) by the
data-loader worker that serves its windows.

Decoding a window's frames with a seek each (what LeRobot's reader does) costs ten seeks and
decodes per window. Here the order of windows is planned so that a worker's batches come from a
few resident segments at a time: the epoch's segments are shuffled and dealt to the
(rank, worker) streams, each stream takes them `resident` at a time, and the windows of those
`resident` segments are shuffled together. So

- every window is served once per epoch across ranks and workers, as with a full shuffle;
- a micro-batch draws its windows from `resident` segments (of `segment_frames` frames), not
  from the whole dataset: neighbouring frames of a segment meet in the same batch more often
  than under a full shuffle. With the defaults (16 segments of 50 frames) a batch of 32 comes
  from 14 segments on average (12 to 16), where a full shuffle of a large dataset draws 32;
- the order is a pure function of (seed, epoch, ranks, workers), so a resume replays it;
- a worker holds at most `resident` decoded segments: memory is bounded by the loader, not by
  the dataset.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch.utils.data import Sampler

from univlat.data.image_transforms import ViewTransform

SEGMENT_FRAMES = 50
RESIDENT_SEGMENTS = 16


@dataclass(frozen=True)
class TransformedFrames:
    """A frame source seen through a view transform (uint8 in, uint8 out): a trainable encoder
    trains on what deployment feeds it. Picklable like the source it wraps."""

    source: Callable[[], np.ndarray]
    transform: ViewTransform
    batch_frames: int = 256

    @property
    def views(self) -> int | None:
        return getattr(self.source, "views", None)

    def __call__(self) -> np.ndarray:
        return self._apply(self.source())

    def segment(self, start: int, stop: int) -> np.ndarray:
        return self._apply(self.source.segment(start, stop))

    def _apply(self, frames: np.ndarray) -> np.ndarray:
        """(T, V, H, W, 3) uint8 -> (T, V, size, size, 3) uint8, a few hundred frames at a
        time."""
        out = []
        for lo in range(0, len(frames), self.batch_frames):
            imgs = torch.from_numpy(frames[lo:lo + self.batch_frames]).permute(0, 1, 4, 2, 3)
            out.append(self.transform(imgs).permute(0, 1, 3, 4, 2).contiguous().numpy())
        return np.concatenate(out)


@dataclass(frozen=True)
class SegmentPlan:
    """Episodes (in a WindowDataset's order) cut into segments of `length` anchor frames. The
    window of anchor t of episode e has the flat index offset[e] + t."""

    lengths: tuple[int, ...]
    length: int = SEGMENT_FRAMES

    def __post_init__(self) -> None:
        if self.length < 1:
            raise ValueError(f"segment_frames: expected >= 1, got {self.length}")

    @property
    def offsets(self) -> np.ndarray:
        return np.concatenate([[0], np.cumsum(self.lengths)[:-1]]).astype(np.int64)

    def segments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(first window index, window count, episode) of every segment."""
        firsts, counts, eps = [], [], []
        for e, (T, off) in enumerate(zip(self.lengths, self.offsets, strict=True)):
            starts = np.arange(0, T, self.length)
            firsts.append(off + starts)
            counts.append(np.minimum(self.length, T - starts))
            eps.append(np.full(len(starts), e))
        return (np.concatenate(firsts).astype(np.int64), np.concatenate(counts).astype(np.int64),
                np.concatenate(eps).astype(np.int64))

    def key(self, episode: int, t: int) -> tuple[int, int]:
        """(episode, first anchor) of the segment holding anchor t."""
        return episode, t - t % self.length


class SegmentBatchSampler(Sampler[list[int]]):
    """Micro-batch g of rank r, like `StepBatchSampler`, but planned for segment locality: the
    batches a data-loader worker receives (g % workers) come from one stream of segments.

    Global micro-batch B = g * world + r covers epoch positions [B * micro, (B + 1) * micro),
    as in `StepBatchSampler`, so the ranks together read each window once per epoch."""

    def __init__(self, plan: SegmentPlan, micro_batch: int, world: int = 1, rank: int = 0,
                 seed: int = 42, start: int = 0, workers: int = 0,
                 resident: int = RESIDENT_SEGMENTS) -> None:
        if micro_batch < 1:
            raise ValueError(f"micro batch size must be >= 1, got {micro_batch}")
        if resident < 1:
            raise ValueError(f"resident segments: expected >= 1, got {resident}")
        self.plan, self.micro, self.world, self.rank = plan, micro_batch, world, rank
        self.seed, self.start, self.resident = seed, start, resident
        self.workers = max(1, workers)
        self.n = int(sum(plan.lengths))
        self._orders: dict[int, np.ndarray] = {}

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

    def _index(self, pos: int) -> int:
        epoch, i = divmod(pos, self.n)
        if epoch not in self._orders:
            self._orders = {epoch: self.epoch_order(epoch)}
        return int(self._orders[epoch][i])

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


class SegmentCache:
    """The decoded segments a process holds: the `capacity` most recently used. Each
    data-loader worker has its own (the dataset is copied into it)."""

    def __init__(self, capacity: int = RESIDENT_SEGMENTS) -> None:
        self.capacity = capacity
        self._held: OrderedDict[tuple[int, int], np.ndarray] = OrderedDict()
        self.decoded = 0  # segments decoded so far, for benchmarks and tests

    def get(self, key: tuple[int, int], decode: Callable[[], np.ndarray]) -> np.ndarray:
        if key in self._held:
            self._held.move_to_end(key)
            return self._held[key]
        frames = decode()
        self.decoded += 1
        self._held[key] = frames
        while len(self._held) > self.capacity:
            self._held.popitem(last=False)
        return frames

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in self._held.values())


def segment_frames_for(source, key: tuple[int, int], length: int, horizon: int,
                       episode_length: int) -> np.ndarray:
    """Frames of segment `key` and the `horizon` frames after it (the windows' futures)."""
    _, t0 = key
    return source.segment(t0, min(episode_length, t0 + length + horizon))


def streamable(episodes: Sequence) -> bool:
    """Whether windows must read raw frames from the episodes' sources (none held, no
    features cached) and can (the sources decode segments)."""
    return all(e.images is None and e.image_features is None
               and hasattr(e.frame_source, "segment") for e in episodes)
