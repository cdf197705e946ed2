"""A released (or univlat-fine-tuned) GR00T N1.7 or pi0.5 checkpoint made ready to fine-tune on
LeRobot datasets with skin: the dataset checks that need no weights first (seconds), then the
load, then the dataset read through the checkpoint's own backbone.

One place for `univlat train --base` and `univlat experiment --base`, so both read the same
cameras, in the same order, that the server will later ask for.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from univlat.config import ConfigError
from univlat.data.lerobot import DatasetError, LeRobotDataset
from univlat.data.lerobot_source import DatasetKeys, camera_keys, check_dataset
from univlat.data.normalize import Normalizer
from univlat.data.windows import WindowDataset
from univlat.tactile.layout import SkinLayout
from univlat.train.inputs import layout_overrides, lerobot_training_inputs, training_windows

log = logging.getLogger(__name__)

# the G1 interface every base is fine-tuned to: 46-dim state, 40 x 64 SONIC motion tokens
G1_STATE_DIM, G1_ACTION_DIM, G1_HORIZON = 46, 64, 40


@dataclass
class BaseRun:
    """What a fine-tune on a base needs: the loaded policy and its training windows."""

    kind: str  # 'gr00t' | 'pi05'
    model: Any  # Gr00tPolicy | Pi05Policy
    dataset: WindowDataset
    normalizer: Normalizer
    views: tuple[str, ...]  # the cameras read, in the policy's order


def base_kind(path: str | Path) -> str:
    """'gr00t' or 'pi05' for a checkpoint directory; a clear error otherwise."""
    from univlat.model.checkpoint_io import release_kind

    kind = release_kind(path)
    if kind is None:
        raise ConfigError(f"--base {path}: neither a GR00T N1.7 nor a pi0.5 checkpoint directory "
                          "(`univlat checkpoint inspect` says what it is)")
    return kind


def base_views(path: str | Path, kind: str, embodiment: str = "new_embodiment"
               ) -> tuple[str, ...] | None:
    """The camera names a base reads (GR00T: its modality config; a univlat pi0.5 fine-tune:
    its own); None: a released pi0.5, fine-tuned on the dataset's own cameras (as LeRobot
    does)."""
    if kind == "gr00t":
        from univlat.model.gr00t.checkpoint import read_assets

        video = read_assets(path, embodiment, processor=False).modality("video")
        return tuple(video["modality_keys"]) if video.get("modality_keys") else None
    from univlat.model.pi05.release import UNIVLAT_SECTION, read_release

    own = read_release(path).config.get(UNIVLAT_SECTION, {}).get("views")
    return tuple(own) if own else None


def check_base_datasets(paths: Sequence[str | Path], layout: SkinLayout, keys: DatasetKeys
                        ) -> tuple[str, ...]:
    """Every dataset has the skin, state, actions and the base's cameras, and all name their
    cameras alike; returns those camera names (before any weight is read)."""
    datasets = [LeRobotDataset(path) for path in paths]
    for ds in datasets:
        problems = check_dataset(ds, layout, keys)
        if problems:
            raise DatasetError("; ".join(problems))
    names = {tuple(k.rsplit(".", 1)[-1] for k in camera_keys(ds, keys)) for ds in datasets}
    if len(names) > 1:
        raise DatasetError(f"--data: the datasets name their cameras differently {sorted(names)};"
                           " one policy reads one set of views")
    return next(iter(names))


def load_base_policy(base: str | Path, variant: str, layout: SkinLayout,
                     views: Sequence[str], overrides: dict[str, Any] | None = None,
                     embodiment: str = "new_embodiment", state_dim: int = G1_STATE_DIM,
                     action_dim: int = G1_ACTION_DIM, device: str | None = None) -> Any:
    """`base` loaded as `variant` for `layout`'s skin, reading `views`, with the G1 interface
    by default (46-dim state, 40 x 64 motion tokens); the new modules are seeded by
    `optim.seed` (default 42). `overrides`: dotted config fields on top of the checkpoint's."""
    kind = base_kind(base)
    overrides = {k: v for k, v in (overrides or {}).items() if k != "backbone.kind"}
    overrides.update(layout_overrides(layout))
    torch.manual_seed(int(overrides.get("optim.seed", 42)))
    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    if kind == "pi05":
        from univlat.model.pi05.checkpoint import load_pi05

        model, report, _ = load_pi05(base, variant, overrides=overrides, state_dim=state_dim,
                                     action_dim=action_dim, horizon=G1_HORIZON, device=device)
        model.camera_views = tuple(views)  # what the saved checkpoint will ask the server for
    else:
        from univlat.model.gr00t.checkpoint import load_gr00t

        model, report, _ = load_gr00t(base, variant, tag=embodiment, overrides=overrides,
                                      state_dim=state_dim, action_dim=action_dim,
                                      device=device)
    log.info("base %s: %d tensors loaded, %d new (initialised here), %d ignored",
             base, len(report.loaded), len(report.new), len(report.ignored))
    return model


def prepare_base_run(base: str | Path, variant: str, data: Sequence[str | Path],
                     layout: SkinLayout, overrides: dict[str, Any] | None = None,
                     embodiment: str = "new_embodiment", deadband: float = 2.0,
                     cache_dir: Path | bool | None = True, progress: bool = True,
                     device: str | None = None, segment_frames: int | None = None,
                     resident_segments: int | None = None) -> BaseRun:
    """Load `base` as `variant` with the G1 interface and read `data` through its backbone.

    `overrides`: dotted config fields on top of the checkpoint's own (the recipe: optim.*);
    the new modules' initialisation is seeded by `optim.seed` (default 42)."""
    kind = base_kind(base)
    keys = DatasetKeys(views=base_views(base, kind, embodiment))
    views = check_base_datasets(data, layout, keys)
    model = load_base_policy(base, variant, layout, views, overrides, embodiment, device=device)
    cfg = model.cfg
    episodes, normalizer = lerobot_training_inputs(data, cfg, layout, model.backbone,
                                                   deadband=deadband, cache_dir=cache_dir,
                                                   progress=progress, keys=keys)
    dataset = training_windows(cfg, episodes, normalizer, segment_frames, resident_segments)
    return BaseRun(kind, model, dataset, normalizer, views)
