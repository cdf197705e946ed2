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
import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from univlat.data.checks import UnwiredTally, episode_problems
from univlat.data.column_cache import ColumnCache, scale_text
from univlat.data.episodes import Episode
from univlat.data.lerobot import DatasetError, LeRobotDataset
from univlat.tactile.layout import SkinLayout
from univlat.tactile.preprocess import RegionScaleFit, TactilePreprocessor, estimate_baseline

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


def _source(ds: LeRobotDataset, i: int) -> str:
    """Dataset, episode and data-file stamp: what on-disk caches key an episode by."""
    info = ds.episodes[i]
    stamp = ds.data_file(info).stat()
    return f"{ds.root.resolve()}#{info.index}@{stamp.st_size}:{stamp.st_mtime_ns}"


def _width(ds: LeRobotDataset, key: str) -> int:
    return int(np.prod(ds.feature(key).get("shape", [1])))


def _settings(preprocessor: TactilePreprocessor, keys: DatasetKeys, fit: bool) -> str:
    """Everything besides the data that decides an episode's columns."""
    return json.dumps({"keys": [keys.state, keys.action, keys.tactile_prefix,
                                keys.baseline_frames],
                       "layout": preprocessor.layout.to_dict(), "deadband": preprocessor.deadband,
                       "baseline": {k: np.asarray(v).tolist()
                                    for k, v in sorted(preprocessor.baseline.items())},
                       "scale": "fit" if fit else scale_text(preprocessor.region_scale)},
                      sort_keys=True)


def _read_columns(datasets: list[LeRobotDataset], sources: list[str],
                  preprocessor: TactilePreprocessor, keys: DatasetKeys, cache: ColumnCache,
                  fit: bool, progress: bool) -> tuple[list[np.ndarray], list[str]]:
    """Every episode's [state | action | tactile] rows, one episode held at a time: read,
    checked, skin preprocessed unscaled (the region scale fitted on the way), then scaled in
    place once the scale is known. `sources`: every episode's, in the datasets' order.
    Returns the rows and the warnings to say."""
    layout = preprocessor.layout
    fitter = RegionScaleFit(len(layout.regions)) if fit else None
    filled, warnings, todo = [], [], iter(sources)
    total = sum(len(ds.episodes) for ds in datasets)
    bar = tqdm(total=total, desc="reading episodes", unit="ep", disable=not progress)
    for ds in datasets:
        want = [keys.state, keys.action, *[keys.tactile(d) for d in layout.device_names]]
        unwired = UnwiredTally(layout, preprocessor.deadband, keys.baseline_frames)
        for i in range(len(ds.episodes)):
            arrays = ds.load_episode(i, want)
            problems = episode_problems(ds, ds.episodes[i], arrays, action_key=keys.action)
            if problems:
                more = f" (and {len(problems) - 3} more)" if len(problems) > 3 else ""
                raise DatasetError("; ".join(problems[:3]) + more + "; `univlat data "
                                   "validate` lists every problem")
            skin = {d: arrays[keys.tactile(d)] for d in layout.device_names}
            unwired.add(skin)
            base = preprocessor.baseline or {
                d: estimate_baseline(raw, keys.baseline_frames) for d, raw in skin.items()}
            parts = preprocessor.unscaled_features(skin, base)
            if fitter is not None:
                fitter.add(parts)
            state, action = arrays[keys.state], arrays[keys.action]
            T, ds_, da = len(state), state.shape[1], action.shape[1]
            source = next(todo)
            rows = cache.sink(source, (T, ds_ + da + preprocessor.feature_dim))
            rows[:, :ds_], rows[:, ds_:ds_ + da] = state, action
            rows[:, ds_ + da:] = np.concatenate(parts, axis=-1)
            filled.append((source, ds_ + da, cache.park(source, rows)))
            del rows
            bar.update(1)
        warnings += unwired.warnings(str(ds.root))
    bar.close()
    if fitter is not None:
        preprocessor.region_scale = fitter.result()
    scale = preprocessor.region_scale
    per_feature = None if scale is None else np.repeat(scale, layout.feature_dims)  # (F,)
    out = [cache.commit(source, parked, first, per_feature, scale)
           for source, first, parked in filled]
    return out, warnings


def load_episodes(roots: Sequence[str | Path], preprocessor: TactilePreprocessor,
                  keys: DatasetKeys | None = None, fit_region_scale: bool = True,
                  progress: bool = True, defer_frames: bool = False,
                  column_cache: str | Path | None = None) -> list[Episode]:
    """Read every episode of every dataset; tactile features via `preprocessor`.

    With `fit_region_scale`, the per-region normalisation is fitted on these episodes first
    (the preprocessor then carries it, to be saved with the checkpoint). With `defer_frames`
    no video is decoded here: each episode gets an `EpisodeFrames` handle instead, so memory
    holds no frames. With a `column_cache` folder the state, actions and skin features are
    written there and memory-mapped (`univlat.data.column_cache`), so memory holds none of
    them either, and a later read of the same data with the same settings reuses them.
    """
    keys = keys or DatasetKeys()
    layout = preprocessor.layout
    datasets = [LeRobotDataset(r) for r in roots]
    for ds in datasets:
        problems = check_dataset(ds, layout, keys)
        if problems:
            raise DatasetError("; ".join(problems))
    items = [(ds, i) for ds in datasets for i in range(len(ds.episodes))]
    sources = [_source(ds, i) for ds, i in items]
    cache = ColumnCache(column_cache, _settings(preprocessor, keys, fit_region_scale))
    rows, meta = None, cache.read_meta(sources)
    if meta is not None:
        scale = None if meta["region_scale"] is None else np.asarray(meta["region_scale"],
                                                                     np.float32)
        rows = [cache.read(src, scale, ds.episodes[i].length)
                for (ds, i), src in zip(items, sources, strict=True)]
        if all(r is not None for r in rows):
            preprocessor.region_scale = scale
            warnings = meta["warnings"]
            log.info("column cache %s: all %d episodes reused", cache.root, len(rows))
        else:
            rows = None
    if rows is None:
        rows, warnings = _read_columns(datasets, sources, preprocessor, keys, cache,
                                       fit_region_scale, progress)
        cache.write_meta(sources, preprocessor.region_scale, warnings)
    for warning in warnings:
        log.warning(warning)
    episodes = []
    for (ds, i), source, arr in zip(items, sources, rows, strict=True):
        cams = tuple(camera_keys(ds, keys))
        frames = EpisodeFrames(str(ds.root), i, cams)
        ds_, da = _width(ds, keys.state), _width(ds, keys.action)
        info = ds.episodes[i]
        episodes.append(Episode(
            instruction=info.tasks[0] if info.tasks else "",
            state=arr[:, :ds_], action=arr[:, ds_:ds_ + da], tactile=arr[:, ds_ + da:],
            images=None if defer_frames else frames(),  # (T, V, H, W, 3)
            task=info.tasks[0] if info.tasks else ds.root.name, source=source,
            frame_source=frames if defer_frames else None))
    log.info("%d episodes, %d frames from %d dataset(s)", len(episodes),
             sum(len(e) for e in episodes), len(datasets))
    return episodes
