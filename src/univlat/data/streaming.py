"""Windows over video that is never held whole: episodes are cut into segments of a few dozen
frames, each decoded once per epoch (sequentially, from the keyframe before it) by the
data-loader worker that serves its windows.

Decoding a window's frames with a seek each (what LeRobot's reader does) costs ten seeks and
decodes per window. Here the order of windows is planned
(`univlat.train.schedule.SegmentBatchSampler`) so that a worker's batches come from a few
resident segments at a time: the epoch's segments are shuffled and dealt to the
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
        return transform_views(frames, self.transform, self.batch_frames)


def transform_views(frames: np.ndarray, transform: ViewTransform,
                    batch_frames: int = 256) -> np.ndarray:
    """(T, V, H, W, 3) uint8 -> (T, V, size, size, 3) uint8, a few hundred frames at a time."""
    out = []
    for lo in range(0, len(frames), batch_frames):
        imgs = torch.from_numpy(frames[lo:lo + batch_frames]).permute(0, 1, 4, 2, 3)
        out.append(transform(imgs).permute(0, 1, 3, 4, 2).contiguous().numpy())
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
