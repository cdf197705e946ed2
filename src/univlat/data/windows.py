"""Training windows over episodes: tactile history, K futures and the action chunk, with pad masks.

For an anchor frame t of an episode of length T:
    tactile history  t-3 .. t        index < 0 clamped to 0, flagged in tactile_history_is_pad
    futures          t+1 .. t+K      index > T-1 clamped to T-1, flagged in future_is_pad
    action chunk     t .. t+H-1      index > T-1 clamped to T-1, flagged in action_is_pad
No index ever leaves its episode; padded positions are excluded from every loss.
"""

from __future__ import annotations

import random
from collections.abc import Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from univlat.data.episodes import Episode
from univlat.data.image_transforms import ViewTransform
from univlat.data.normalize import Normalizer
from univlat.data.streaming import (
    RESIDENT_SEGMENTS,
    SEGMENT_FRAMES,
    SegmentCache,
    SegmentPlan,
    segment_frames_for,
    streamable,
)

# batch key -> (the dataset key it comes from, frame offset of its k-th step from the anchor t)
BATCH_KEY_ORIGIN = {
    "state": ("observation.state", None), "state_future": ("observation.state", 1),
    "action": ("action.motion_token", 0), "tactile": ("observation.tactile.*", "history"),
    "tactile_future": ("observation.tactile.*", 1),
    "image_features": ("camera features", None), "images": ("camera frames", None),
    "images_future": ("camera frames", 1), "visual_future_latent": ("camera features", 1),
}


class WindowDataset(Dataset):
    def __init__(self, episodes: Sequence[Episode], history: int = 4, horizon: int = 4,
                 chunk: int = 40, normalizer: Normalizer | None = None,
                 image_transform: ViewTransform | None = None,
                 state_dropout_prob: float = 0.0, segment_frames: int = SEGMENT_FRAMES,
                 resident_segments: int = RESIDENT_SEGMENTS) -> None:
        """`state_dropout_prob`: the normalised state of a sample zeroed with this probability
        (GR00T's processor-level state dropout; Python's `random`, so the model's own random
        stream is untouched and a resume restores it).

        Episodes that hold neither frames nor features but can decode segments of their video
        are streamed (`univlat.data.streaming`): `plan` cuts them into `segment_frames`-frame
        segments and each process holds at most `resident_segments` of them decoded; train
        with a `SegmentBatchSampler` on `plan` so that batches find their segments held."""
        if not episodes:
            raise ValueError("WindowDataset: no episodes given")
        self.episodes = list(episodes)
        self.history, self.horizon, self.chunk = history, horizon, chunk
        self.normalizer = normalizer
        self.image_transform = image_transform  # applied to raw views (random crop in training)
        self.state_dropout_prob = state_dropout_prob
        lengths = np.array([len(e) for e in self.episodes])
        # window i of episode e anchors at frame i - starts[e]: (E + 1,) offsets, not a
        # per-frame table (that would be 16 bytes per frame of the dataset)
        self._starts = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        self.plan = (SegmentPlan(tuple(int(n) for n in lengths), segment_frames)
                     if streamable(self.episodes) else None)
        self.segments = SegmentCache(resident_segments)

    @property
    def resident(self) -> int:
        """Decoded segments a process holds at most (the sampler plans batches for it)."""
        return self.segments.capacity

    def _frames(self, ep_i: int, t: int) -> tuple[np.ndarray | None, int]:
        """The raw views (n, V, H, W, 3) that hold anchor t and its futures, and the episode
        frame their first row is: the held frames, or the decoded segment of t."""
        ep = self.episodes[ep_i]
        if ep.images is not None or self.plan is None:
            return ep.images, 0
        key = self.plan.key(ep_i, t)
        return self.segments.get(key, lambda: segment_frames_for(
            ep.frame_source, key, self.plan.length, self.horizon, len(ep))), key[1]

    def __len__(self) -> int:
        return int(self._starts[-1])

    def anchor(self, index: int) -> tuple[int, int]:
        if not 0 <= index < len(self):
            raise IndexError(f"window {index}: the dataset has {len(self)} windows")
        ep = int(np.searchsorted(self._starts, index, side="right")) - 1
        return ep, int(index - self._starts[ep])

    def __getitem__(self, index: int) -> dict:
        ep_i, t = self.anchor(index)
        ep = self.episodes[ep_i]
        T = len(ep)
        hist = np.arange(t - self.history + 1, t + 1)
        fut = np.arange(t + 1, t + 1 + self.horizon)
        act = np.arange(t, t + self.chunk)
        # history runs off the start only, futures and chunk off the end only
        hist_c, fut_c, act_c = np.maximum(hist, 0), np.minimum(fut, T - 1), np.minimum(act, T - 1)
        norm = self.normalizer.normalize if self.normalizer else (lambda _k, x: x)
        sample = {
            "window": torch.tensor(index),  # where a sample came from, for error messages
            "instruction": ep.instruction,
            "state": torch.from_numpy(norm("state", ep.state[t]).astype(np.float32)),
            "tactile": torch.from_numpy(norm("tactile", ep.tactile[hist_c]).astype(np.float32)),
            "tactile_history_is_pad": torch.from_numpy(hist < 0),
            "action": torch.from_numpy(norm("action", ep.action[act_c]).astype(np.float32)),
            "action_is_pad": torch.from_numpy(act > T - 1),
            "tactile_future": torch.from_numpy(
                norm("tactile", ep.tactile[fut_c]).astype(np.float32)),
            "state_future": torch.from_numpy(norm("state", ep.state[fut_c]).astype(np.float32)),
            "future_is_pad": torch.from_numpy(fut > T - 1),
        }
        frames, first = (None, 0) if ep.image_features is not None else self._frames(ep_i, t)
        if ep.image_features is not None:
            sample["image_features"] = torch.from_numpy(ep.image_features[t].astype(np.float32))
        elif frames is not None:
            sample["images"] = torch.from_numpy(frames[t - first]).permute(0, 3, 1, 2).contiguous()
            if ep.visual_latent is None:  # else the future targets are precomputed latents
                sample["images_future"] = torch.from_numpy(frames[fut_c - first]).permute(
                    0, 1, 4, 2, 3)
            if self.image_transform is not None:
                for key in ("images", "images_future"):
                    if key in sample:
                        sample[key] = self.image_transform(sample[key])
        if ep.visual_latent is not None:
            sample["visual_future_latent"] = torch.from_numpy(
                ep.visual_latent[fut_c].astype(np.float32))
        if self.state_dropout_prob and random.random() < self.state_dropout_prob:
            sample["state"] = torch.zeros_like(sample["state"])
        n_views = ep.image_features if ep.image_features is not None else frames
        if n_views is not None:
            sample["image_mask"] = torch.ones(n_views.shape[1], dtype=torch.bool)
        return sample


    def describe(self, window: int, key: str, step: int | None) -> str:
        """'dataset D, episode E, frame F (key K)' for step `step` of `key` in a window."""
        ep_i, t = self.anchor(window)
        ep = self.episodes[ep_i]
        source, offset = BATCH_KEY_ORIGIN.get(key, (key, None))
        frame = t
        if step is not None and offset is not None:
            frame = t - self.history + 1 + step if offset == "history" else t + offset + step
        frame = int(np.clip(frame, 0, len(ep) - 1))
        root, _, rest = ep.source.rpartition("#")
        where = (f"dataset {root}, episode {rest.split('@')[0]}" if root
                 else f"episode {ep_i} ({ep.task or 'in memory'})")
        return f"{where}, frame {frame} (key {source!r}, batch key {key!r})"

    def non_finite(self, batch: dict) -> list[str]:
        """Where the batch holds NaN or Inf: one line per key, naming the first bad sample."""
        found = []
        for key, value in batch.items():
            if not isinstance(value, torch.Tensor) or not value.is_floating_point():
                continue
            bad = ~torch.isfinite(value)
            if not bool(bad.any()):
                continue
            b, *rest = (int(i) for i in torch.nonzero(bad)[0])
            step = rest[0] if rest and value.ndim > 2 else None
            window = int(batch["window"][b]) if "window" in batch else None
            found.append(self.describe(window, key, step) if window is not None
                         else f"batch key {key!r}, sample {b}")
        return found


def collate_windows(samples: list[dict]) -> dict:
    """Stack tensors; keep strings as lists."""
    out = {}
    for key in samples[0]:
        values = [s[key] for s in samples]
        out[key] = torch.stack(values) if isinstance(values[0], torch.Tensor) else list(values)
    return out
