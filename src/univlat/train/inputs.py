"""LeRobot datasets -> everything training needs: episodes with cached visual features (or, for
a trainable image encoder, their uint8 frames), the normaliser (carrying the skin
preprocessing and view transform a deployment must reuse)."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

from univlat.config import PolicyConfig
from univlat.data.episodes import Episode
from univlat.data.image_transforms import ViewTransform
from univlat.data.lerobot_source import DatasetKeys, load_episodes
from univlat.data.normalize import Normalizer
from univlat.data.streaming import RESIDENT_SEGMENTS, SEGMENT_FRAMES
from univlat.data.windows import WindowDataset
from univlat.model.backbone import VisionLanguageBackbone
from univlat.model.scratch_encoder import ScratchImageEncoder
from univlat.model.visual_cache import cache_visual_features, default_cache_dir
from univlat.tactile.layout import SkinLayout
from univlat.tactile.preprocess import TactilePreprocessor


def layout_overrides(layout: SkinLayout) -> dict:
    """Config overrides that size the tactile pathway for `layout`."""
    return {"tactile.region_names": list(layout.region_names),
            "tactile.region_dims": list(layout.feature_dims)}


def lerobot_training_inputs(paths: Sequence[str | Path], cfg: PolicyConfig, layout: SkinLayout,
                            encoder: VisionLanguageBackbone | ScratchImageEncoder,
                            deadband: float = 2.0, cache_dir: Path | bool | None = True,
                            progress: bool = True, keys: DatasetKeys | None = None,
                            defer_frames: bool = True) -> tuple[list[Episode], Normalizer]:
    """Read datasets through the one skin path, encode frames once, fit the normaliser.

    With a trainable encoder (`encoder.needs_raw_frames`: backbone.kind 'scratch') frames are
    not encoded but kept as uint8 in the deployment view transform, and windows deliver them
    as `images` (B, V, 3, H, W).
    `cache_dir`: True for the default on-disk caches, a path, or False/None for none: the
    visual features land there, the episodes' memory-mapped columns in `columns/` beside them
    (under the default, `~/.cache/univlat/columns`).
    `keys`: the dataset's feature names (`keys.views`: the cameras the policy reads, in order).
    `defer_frames`: decode each episode's video only to encode it, and a trainable encoder's
    windows stream their frames (False: every episode's frames read first and held, the old
    way; `benchmarks/bench_data_memory.py` compares them)."""
    pre = TactilePreprocessor(layout, deadband=deadband)
    if cache_dir is True:
        cache_dir = Path(default_cache_dir())
        columns = cache_dir.parent / "columns"
    else:
        columns = Path(cache_dir) / "columns" if cache_dir else None
    # frames decoded one episode at a time by the feature cache, never all held at once
    episodes = load_episodes(paths, pre, keys=keys, progress=progress,
                             defer_frames=defer_frames, column_cache=columns)
    size = cfg.backbone.image_size
    # a pretrained VLM brings its own image transforms (its processor); ours crop and resize
    pretrained = cfg.backbone.kind in ("qwen3vl", "paligemma")
    transform = None if pretrained else ViewTransform(size=size, resize=size, train=False)
    cache_visual_features(episodes, encoder, progress=progress, transform=transform,
                          cache_dir=cache_dir or None, hold_frames=not defer_frames)
    if pretrained:  # q01/q99: GR00T clips, pi0.5 does not
        mode = "quantile" if cfg.backbone.kind == "qwen3vl" else "quantile_unclipped"
        normalizer = Normalizer.fit(episodes, {"state": mode, "action": mode,
                                               "tactile": "identity"})
    else:
        normalizer = Normalizer.fit(episodes)
    normalizer.extras["tactile_preprocessor"] = pre.to_dict()
    if transform is not None:
        normalizer.extras["image_transform"] = dataclasses.asdict(transform)
    return episodes, normalizer


def training_windows(cfg: PolicyConfig, episodes: Sequence[Episode], normalizer: Normalizer,
                     segment_frames: int | None = None,
                     resident_segments: int | None = None) -> WindowDataset:
    """The windows a policy of `cfg` trains on: its tactile history, prediction horizon and
    action chunk; streamed video in `segment_frames`-frame segments, `resident_segments` of
    them decoded per data-loader worker (None: the defaults of `univlat.data.streaming`)."""
    segment_frames = segment_frames or SEGMENT_FRAMES
    resident_segments = resident_segments or RESIDENT_SEGMENTS
    return WindowDataset(episodes, history=cfg.tactile.history, horizon=cfg.prediction.horizon,
                         chunk=cfg.head.action_horizon, normalizer=normalizer,
                         state_dropout_prob=cfg.head.state_dropout_prob,
                         segment_frames=segment_frames, resident_segments=resident_segments)
