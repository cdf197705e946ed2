"""A dataset's skin statistics for tools that read it frame by frame (LeRobot's trainer): every
episode's baseline and the per-region scale, fitted as `load_episodes` fits them.

Our own loader reads whole episodes, so it takes each episode's baseline from its first frames
on the way. A frame-wise reader sees one window at a time and cannot; it looks the baseline up
by `episode_index` instead, from this table. One pass over the skin columns only (no video, no
state), one episode held at a time.
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from univlat.data.lerobot import DatasetError, LeRobotDataset
from univlat.tactile.layout import SkinLayout
from univlat.tactile.preprocess import RegionScaleFit, TactilePreprocessor, estimate_baseline


@dataclass(frozen=True)
class SkinFit:
    region_scale: np.ndarray  # (R,) in layout region order
    baselines: dict[str, np.ndarray]  # device -> (E, C): row e is episode_index e's baseline


def _dataset_stamp(root: Path) -> tuple:
    """What invalidates a fit: the data files' names, sizes and mtimes."""
    files = sorted((root / "data").rglob("*.parquet"))
    return tuple((str(f), f.stat().st_size, f.stat().st_mtime_ns) for f in files)


def fit_skin(root: str | Path, layout: SkinLayout, deadband: float = 2.0,
             baseline_frames: int = 10, tactile_prefix: str = "observation.tactile."
             ) -> SkinFit:
    """Baselines (mean of each episode's first `baseline_frames` frames) and the region scale
    (the 0.99 quantile of a region's non-zero unscaled features) of a LeRobot dataset.

    Cached per process: LeRobot's trainer builds the policy and its processors apart, and
    both need it."""
    root = Path(root)
    return _fit(str(root), json.dumps(layout.to_dict(), sort_keys=True), float(deadband),
                int(baseline_frames), tactile_prefix, _dataset_stamp(root))


@functools.lru_cache(maxsize=8)
def _fit(root: str, layout_json: str, deadband: float, baseline_frames: int,
         tactile_prefix: str, _stamp: tuple) -> SkinFit:
    layout = SkinLayout.from_dict(json.loads(layout_json))
    ds = LeRobotDataset(root)
    keys = {d.name: f"{tactile_prefix}{d.name}" for d in layout.devices}
    missing = [k for k in keys.values() if ds.feature(k) is None]
    if missing:
        raise DatasetError(f"{root}: no skin features {missing} for layout {layout.name!r}; "
                           f"the dataset has {sorted(ds.features)}")
    skin = TactilePreprocessor(layout, deadband)
    fit = RegionScaleFit(len(layout.regions))
    count = 1 + max(ep.index for ep in ds.episodes)
    baselines = {d.name: np.zeros((count, d.channels), np.float32) for d in layout.devices}
    for i, ep in enumerate(ds.episodes):
        arrays = ds.load_episode(i, list(keys.values()))
        raw = {d: np.asarray(arrays[k], np.float32) for d, k in keys.items()}
        base = {d: estimate_baseline(r, baseline_frames) for d, r in raw.items()}
        for d, b in base.items():
            baselines[d][ep.index] = b
        fit.add(skin.unscaled_features(raw, base))
    return SkinFit(fit.result(), baselines)
