"""LeRobot datasets -> training episodes, through the one tactile preprocessing path.

Keys (the G1 recording convention): proprio `observation.state` (46), action
`action.motion_token` (64: GR00T's modality key, a slice of the `action` column named in
meta/modality.json, or in older datasets its own column), raw skin
`observation.tactile.<device>` (uint8 per device of the layout), camera views = every
video/image key (stereo = two keys, sorted by name), or, when the policy names its views (a
GR00T checkpoint's modality config), the keys ending in those names, in that order.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from univlat.data.checks import UnwiredTally, episode_problems
from univlat.data.episodes import Episode
from univlat.data.lerobot import DatasetError, LeRobotDataset
from univlat.tactile.layout import SkinLayout
from univlat.tactile.preprocess import TactilePreprocessor, estimate_baseline

log = logging.getLogger(__name__)


@dataclass
class DatasetKeys:
    state: str = "observation.state"
    action: str = "action.motion_token"
    tactile_prefix: str = "observation.tactile."
    baseline_frames: int = 10  # per-episode baseline when no calibration file is given
    #: camera names in the policy's order (`observation.images.<view>`); None: every video or
    #: image feature, sorted by key
    views: tuple[str, ...] | None = None

    def tactile(self, device: str) -> str:
        return f"{self.tactile_prefix}{device}"


def image_keys(ds: LeRobotDataset) -> list[str]:
    return sorted(k for k, f in ds.features.items() if f.get("dtype") in ("video", "image"))


def _view_key(ds: LeRobotDataset, view: str) -> str | None:
    matches = [k for k in image_keys(ds) if k == view or k.rsplit(".", 1)[-1] == view]
    return matches[0] if len(matches) == 1 else None


def camera_problems(ds: LeRobotDataset, keys: DatasetKeys) -> list[str]:
    if keys.views is None:
        return [] if image_keys(ds) else [f"{ds.root}: no video or image feature (camera views)"]
    return [f"{ds.root}: camera view {v!r} missing: the policy's views are {list(keys.views)}, "
            f"the dataset's camera keys are {image_keys(ds)} (rename the features, e.g. "
            f"observation.images.{v})" for v in keys.views if _view_key(ds, v) is None]


def camera_keys(ds: LeRobotDataset, keys: DatasetKeys) -> list[str]:
    """The dataset's camera feature keys in the order the policy reads its views."""
    if keys.views is None:
        return image_keys(ds)
    problems = camera_problems(ds, keys)
    if problems:
        raise DatasetError("; ".join(problems))
    return [str(_view_key(ds, v)) for v in keys.views]


def check_dataset(ds: LeRobotDataset, layout: SkinLayout, keys: DatasetKeys,
                  state_dim: int = 46, action_dim: int = 64) -> list[str]:
    """Every mismatch between a dataset's features and what the policy expects."""
    problems = []
    expect = {keys.state: [state_dim], keys.action: [action_dim],
              **{keys.tactile(d.name): [d.channels] for d in layout.devices}}
    for key, shape in expect.items():
        feat = ds.feature(key)
        if feat is None:
            problems.append(f"{ds.root}: feature {key!r} missing (expected shape {shape})")
        elif list(feat.get("shape", [])) != shape:
            problems.append(f"{ds.root}: feature {key!r} has shape {feat.get('shape')}, "
                            f"expected {shape}")
    return problems + camera_problems(ds, keys)


@functools.lru_cache(maxsize=8)
def _open_dataset(root: str) -> LeRobotDataset:
    return LeRobotDataset(root)


def _view_size_problems(ds: LeRobotDataset, i: int, views: dict[str, np.ndarray]) -> list[str]:
    """Training stacks the cameras: they must share one size."""
    sizes = {k: v.shape[1:] for k, v in views.items()}
    if len(set(sizes.values())) <= 1:
        return []
    return [f"{ds.root}: episode {ds.episodes[i].index}: camera views differ in size {sizes}; "
            "training needs one size"]


@dataclass(frozen=True)
class EpisodeFrames:
    """One episode's camera views, decoded when called: (T, V, H, W, 3) uint8. Picklable, so
    a data-loader worker can decode them."""

    root: str
    episode: int
    keys: tuple[str, ...]

    @property
    def views(self) -> int:
        return len(self.keys)

    def __call__(self) -> np.ndarray:
        ds = _open_dataset(self.root)
        arrays = ds.load_episode(self.episode, list(self.keys))
        problems = episode_problems(ds, ds.episodes[self.episode], arrays)
        problems += _view_size_problems(ds, self.episode, arrays)
        if problems:
            raise DatasetError("; ".join(problems))
        return np.stack([arrays[k] for k in self.keys], axis=1)

    def segment(self, start: int, stop: int) -> np.ndarray:
        """Frames [start, stop) of every view, (stop - start, V, H, W, 3) uint8."""
        ds = _open_dataset(self.root)
        views = {k: ds.video_frames(self.episode, k, start, stop) for k in self.keys}
        problems = _view_size_problems(ds, self.episode, views)
        if problems:
            raise DatasetError(problems[0])
        return np.stack([views[k] for k in self.keys], axis=1)


def load_episodes(roots: Sequence[str | Path], preprocessor: TactilePreprocessor,
                  keys: DatasetKeys | None = None, fit_region_scale: bool = True,
                  progress: bool = True, defer_frames: bool = False) -> list[Episode]:
    """Read every episode of every dataset; tactile features via `preprocessor`.

    With `fit_region_scale`, the per-region normalisation is fitted on these episodes first
    (the preprocessor then carries it, to be saved with the checkpoint). With `defer_frames`
    no video is decoded here: each episode gets an `EpisodeFrames` handle instead, so memory
    holds the state, actions and skin, not the frames.
    """
    keys = keys or DatasetKeys()
    layout = preprocessor.layout
    datasets = [LeRobotDataset(r) for r in roots]
    for ds in datasets:
        problems = check_dataset(ds, layout, keys)
        if problems:
            raise DatasetError("; ".join(problems))
    raw_eps: list[tuple[LeRobotDataset, int, dict]] = []
    total = sum(len(ds.episodes) for ds in datasets)
    bar = tqdm(total=total, desc="reading episodes", unit="ep", disable=not progress)
    for ds in datasets:
        want = [keys.state, keys.action, *[keys.tactile(d) for d in layout.device_names],
                *([] if defer_frames else camera_keys(ds, keys))]
        unwired = UnwiredTally(layout, preprocessor.deadband, keys.baseline_frames)
        for i in range(len(ds.episodes)):
            arrays = ds.load_episode(i, want)
            problems = episode_problems(ds, ds.episodes[i], arrays, action_key=keys.action)
            problems += _view_size_problems(
                ds, i, {k: arrays[k] for k in camera_keys(ds, keys) if k in arrays})
            if problems:
                more = f" (and {len(problems) - 3} more)" if len(problems) > 3 else ""
                raise DatasetError("; ".join(problems[:3]) + more + "; `univlat data "
                                   "validate` lists every problem")
            unwired.add({d: arrays[keys.tactile(d)] for d in layout.device_names})
            raw_eps.append((ds, i, arrays))
            bar.update(1)
        for warning in unwired.warnings(str(ds.root)):
            log.warning(warning)
    bar.close()
    baselines = []
    for _, _, arrays in raw_eps:
        if preprocessor.baseline:
            baselines.append(preprocessor.baseline)
        else:
            baselines.append({d: estimate_baseline(arrays[keys.tactile(d)], keys.baseline_frames)
                              for d in layout.device_names})
    frames = [{d: a[keys.tactile(d)] for d in layout.device_names} for _, _, a in raw_eps]
    if fit_region_scale:
        preprocessor.fit_region_scale(frames, baselines=baselines)
    episodes = []
    for (ds, i, arrays), base, tact in zip(raw_eps, baselines, frames, strict=True):
        cams = camera_keys(ds, keys)
        views = None if defer_frames else np.stack([arrays[k] for k in cams], axis=1)
        info = ds.episodes[i]
        stamp = ds.data_file(info).stat()
        episodes.append(Episode(
            instruction=info.tasks[0] if info.tasks else "",
            state=arrays[keys.state].astype(np.float32),
            action=arrays[keys.action].astype(np.float32),
            tactile=preprocessor(tact, base).astype(np.float32), images=views,  # (T, V, H, W, 3)
            task=info.tasks[0] if info.tasks else ds.root.name,
            source=f"{ds.root.resolve()}#{info.index}@{stamp.st_size}:{stamp.st_mtime_ns}",
            frame_source=EpisodeFrames(str(ds.root), i, tuple(cams)) if defer_frames else None))
    log.info("%d episodes, %d frames from %d dataset(s)", len(episodes),
             sum(len(e) for e in episodes), len(datasets))
    return episodes
