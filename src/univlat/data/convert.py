"""`univlat data convert`: any readable dataset -> LeRobot v3.0 in GR00T's schema.

The source may be v2.1 or v3.0, and either layout: the older one with each action part in its
own `action.<part>` column (ours wrote `action.motion_token`), or one `action` column. The
copy has one `action` column (the parts concatenated in info.json's order, as LeRobot's
policies read it) and `meta/modality.json` naming each part's slice (as GR00T reads it), so
every reader of the old key, ours included, reads the same values.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from univlat.data.lerobot import AUTO_KEYS, LeRobotDataset
from univlat.data.lerobot_writer import LeRobotWriter
from univlat.data.modality import LANGUAGE_KEY, SONIC_STATE_GROUPS, slices
from univlat.data.video import DEFAULT_CODEC

IMAGE_DTYPES = ("video", "image")
TACTILE_PREFIX = "observation.tactile."


def action_parts(ds: LeRobotDataset) -> list[str]:
    """The separate `action.<part>` columns of the older layout, in info.json's order."""
    if "action" in ds.features:
        return []
    return [k for k, f in ds.features.items()
            if k.startswith("action.") and f.get("dtype") not in (*IMAGE_DTYPES, "string")]


def _width(feature: dict) -> int:
    return int(np.prod(feature.get("shape", [1]) or [1]))


def schema_of(ds: LeRobotDataset) -> tuple[dict[str, dict], dict]:
    """(features, modality) of the converted copy."""
    parts = action_parts(ds)
    features: dict[str, dict] = {}
    for key, feat in ds.features.items():
        if key in AUTO_KEYS:
            continue
        if key in parts:
            if key == parts[0]:  # the joined column takes the first part's place
                features["action"] = {"dtype": "float32",
                                      "shape": [sum(_width(ds.features[k]) for k in parts)],
                                      "names": None}
            continue
        features[key] = {k: v for k, v in feat.items() if k != "info"}
    modality = {kind: dict(entries) for kind, entries in ds.modality.items()}
    if parts:
        modality["action"] = slices([(k.removeprefix("action."), _width(ds.features[k]))
                                     for k in parts])
    state = features.get("observation.state")
    if "state" not in modality and state is not None and \
            _width(state) == sum(w for _, w in SONIC_STATE_GROUPS):
        modality["state"] = slices(SONIC_STATE_GROUPS)  # the G1 convention of our recordings
    cameras = [k for k, f in features.items() if f.get("dtype") in IMAGE_DTYPES]
    modality.setdefault("video", {k.rsplit(".", 1)[-1]: {"original_key": k} for k in cameras})
    skin = [k for k in features if k.startswith(TACTILE_PREFIX)]
    if skin:
        modality.setdefault("tactile", {k.removeprefix(TACTILE_PREFIX): {"original_key": k}
                                        for k in skin})
    modality.setdefault("annotation", {LANGUAGE_KEY.removeprefix("annotation."):
                                       {"original_key": "task_index"}})
    return features, modality


def convert_dataset(src: str | Path, dst: str | Path, codec: str = DEFAULT_CODEC) -> Path:
    """Rewrite `src` at `dst` as v3.0 in GR00T's schema (written whole, then renamed)."""
    ds = LeRobotDataset(src)
    parts = action_parts(ds)
    features, modality = schema_of(ds)
    read = [k for k in ds.features if k not in AUTO_KEYS]
    writer = LeRobotWriter(dst, ds.fps, features, ds.info.get("robot_type") or "unknown", codec,
                           modality=modality)
    try:
        for i, ep in enumerate(ds.episodes):
            arrays = ds.load_episode(i, read)
            if parts:
                joined = [arrays.pop(k).reshape(ep.length, -1) for k in parts]
                arrays["action"] = np.concatenate(joined, axis=1).astype(np.float32)
            writer.add_episode(arrays, ep.tasks[0] if ep.tasks else "")
        return writer.finalize()
    except BaseException:
        writer.abort()
        raise
