"""Statistics of LeRobot datasets: per episode as the writer sees each one, and the dataset's
from those, the way LeRobot 0.6.1 combines them (`aggregate_stats`), so a dataset of any size
gets its stats.json without holding more than one episode.

Combining: min and max of the episodes' min and max; the count-weighted mean; the pooled
variance (each episode's variance plus its mean's squared distance to the total mean,
count-weighted); quantiles as the count-weighted mean of the episodes' quantiles. That last
one is an approximation (exact global quantiles cannot be recovered from per-episode ones):
LeRobot 0.6.1 makes the same one; later LeRobot keeps an envelope instead (the minimum for
quantiles up to q50, the maximum above).
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from univlat.data.normalize import compute_stats

QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)


def vector_stats(values: np.ndarray) -> dict[str, list]:
    """min/max/mean/std/count and q01/q10/q50/q90/q99 per channel of (T, ...) values."""
    flat = np.asarray(values, np.float64).reshape(len(values), -1)
    s = compute_stats(flat)
    for q in QUANTILES[1:4]:
        s[f"q{int(q * 100):02d}"] = np.quantile(flat, q, axis=0).tolist()
    return s


def sampled_frames(frames: np.ndarray) -> np.ndarray:
    """The frames LeRobot's statistics look at: ~100 spread over the episode (all of a
    shorter one), sides above 300 px subsampled towards 150 px."""
    T = len(frames)
    count = max(min(100, T), min(int(T ** 0.75), 10_000))
    picked = frames[np.round(np.linspace(0, T - 1, count)).astype(int)]
    H, W = picked.shape[1:3]
    if max(H, W) >= 300:
        step = int(max(H, W) / 150)
        picked = picked[:, ::step, ::step]
    return picked


def image_stats(frames: np.ndarray) -> dict[str, list]:
    """Per-channel statistics of (T, H, W, 3) uint8 frames, as LeRobot writes them: values in
    [0, 1], each statistic shaped (3, 1, 1), `count` the number of frames sampled."""
    picked = sampled_frames(np.asarray(frames))
    pixels = picked.reshape(-1, picked.shape[-1]).astype(np.float64) / 255.0  # (N*H*W, 3)
    s = vector_stats(pixels)
    out = {k: np.asarray(v).reshape(-1, 1, 1).tolist() for k, v in s.items() if k != "count"}
    out["count"] = [len(picked)]
    return out


class StatsAccumulator:
    """The running form of `aggregate_stats`: per-episode statistics go in one at a time, so a
    writer keeps a few sums per feature, not every episode's."""

    def __init__(self) -> None:
        self.count = 0.0
        self._sums: dict[str, np.ndarray] = {}

    def add(self, part: dict[str, list]) -> None:
        n = float(np.asarray(part["count"]).reshape(-1)[0])
        arr = {k: np.asarray(v, np.float64) for k, v in part.items() if k != "count"}
        terms = {"mean": n * arr["mean"], "second": n * (arr["std"] ** 2 + arr["mean"] ** 2),
                 **{k: n * v for k, v in arr.items() if k.startswith("q") and k[1:].isdigit()}}
        if not self._sums:
            self._sums = {**terms, "min": arr["min"], "max": arr["max"]}
        else:
            for k, v in terms.items():
                if k not in self._sums or self._sums[k].shape != v.shape:
                    raise ValueError(f"episode statistics: {k!r} has shape {v.shape}, earlier "
                                     f"episodes' {getattr(self._sums.get(k), 'shape', None)}")
                self._sums[k] = self._sums[k] + v
            self._sums["min"] = np.minimum(self._sums["min"], arr["min"])
            self._sums["max"] = np.maximum(self._sums["max"], arr["max"])
        self.count += n

    def result(self) -> dict[str, list]:
        if not self._sums:
            raise ValueError("aggregate_stats: no per-episode statistics to combine")
        mean = self._sums["mean"] / self.count
        var = np.maximum(self._sums["second"] / self.count - mean ** 2, 0.0)
        out = {"min": self._sums["min"], "max": self._sums["max"], "mean": mean,
               "std": np.sqrt(var)}
        out.update({k: v / self.count for k, v in self._sums.items()
                    if k.startswith("q") and k[1:].isdigit()})
        result = {k: v.tolist() for k, v in out.items()}
        result["count"] = [int(self.count)]
        return result


def aggregate_stats(parts: Sequence[dict[str, list]]) -> dict[str, list]:
    """One feature's dataset statistics from its per-episode ones (see the module text)."""
    acc = StatsAccumulator()
    for part in parts:
        acc.add(part)
    return acc.result()


def recompute_stats(ds, progress: bool = True) -> dict[str, dict[str, list]]:
    """stats.json's content from the data of a `LeRobotDataset`: every numeric feature and
    video, episode by episode (videos decoded), combined as above. Holds one episode."""
    from tqdm.auto import tqdm

    keys = [k for k, f in ds.features.items() if f.get("dtype") not in ("string", "language")]
    accs = {k: StatsAccumulator() for k in keys}
    for i in tqdm(range(len(ds.episodes)), desc="stats", unit="ep", disable=not progress):
        arrays = ds.load_episode(i, keys)
        for key, values in arrays.items():
            is_video = ds.features[key].get("dtype") in ("video", "image")
            accs[key].add(image_stats(values) if is_video else vector_stats(values))
    return {k: acc.result() for k, acc in accs.items()}


def write_stats(root: str | Path, stats: dict[str, dict[str, list]]) -> None:
    """meta/stats.json replaced atomically: a reader never sees half a file."""
    path = Path(root) / "meta/stats.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(stats))
    os.replace(tmp, path)
