"""The rollout trace file: one closed-loop episode's raw skin stream and task events (`.npz`).

Written by the simulator's evaluator (one per traced episode), read by the contact-dynamics,
body-map and drift analyses; it lives below both so that each side reads one format:

    time              (T,) float64   seconds of each skin frame (the 100 Hz stream)
    tactile.<device>  (T, C) uint8   raw counts of each recorded device (at least `right_arm`)
    events            0-d str        optional: JSON [[t, name], ...], e.g. "handover",
                                     "place:<kind>", "remove" (Basket Loading's task events)
    label             0-d str        optional: what to call the rollout in a legend
    task              0-d str        optional: the simulator task it was rolled out on
    state             (S, 46)        optional: per 50 Hz control step, the proprio the policy saw
    base_pose         (S, 3)         optional: the true base pose (x, y, yaw), analysis only
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from univlat.tactile.preprocess import estimate_baseline

Event = tuple[float, str]
TACTILE_PREFIX = "tactile."  # rollout npz keys
EXTRA_ARRAYS = ("state", "base_pose")  # the optional per-control-step arrays
TOUCH_COUNTS = 20  # a taxel this far above its first reading counts as touched


@dataclass
class Recording:
    """Raw skin frames of one episode: what both the trace and the body map are drawn from."""

    label: str
    time: np.ndarray  # (T,) s
    frames: dict[str, np.ndarray]  # device -> (T, C) uint8
    events: list[Event]


def normalise_events(events: Iterable) -> list[Event]:
    """[[t, name], ...] (JSON) or [(t, name), ...] -> sorted [(float, str), ...]."""
    out = []
    for e in events or ():
        if len(e) != 2:
            raise ValueError(f"event {e!r}: expected (time, name)")
        out.append((float(e[0]), str(e[1])))
    return sorted(out, key=lambda e: e[0])


def write_rollout(path: str | Path, time: np.ndarray, frames: Mapping[str, np.ndarray],
                  events: Iterable = (), label: str = "", task: str = "",
                  extra: Mapping[str, np.ndarray | None] | None = None) -> Path:
    """Write a rollout trace file in the module docstring's format, atomically (a reader never
    sees half a file). `extra` holds `state` / `base_pose`; None values are left out."""
    path = Path(path)
    time = np.asarray(time, dtype=np.float64)
    arrays: dict[str, np.ndarray] = {"time": time}
    for dev, raw in frames.items():
        raw = np.asarray(raw)
        if raw.ndim != 2 or len(raw) != len(time):
            raise ValueError(f"frames[{dev!r}]: expected shape ({len(time)}, C), got {raw.shape}")
        arrays[TACTILE_PREFIX + dev] = raw.astype(np.uint8)
    arrays["events"] = np.asarray(json.dumps([[t, n] for t, n in normalise_events(events)]))
    if label:
        arrays["label"] = np.asarray(label)
    if task:
        arrays["task"] = np.asarray(task)
    for key, value in (extra or {}).items():
        if key not in EXTRA_ARRAYS:
            raise KeyError(f"extra: unknown array {key!r}; expected one of {EXTRA_ARRAYS}")
        if value is not None:
            arrays[key] = np.asarray(value)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)
    return path


def read_rollout(npz_path: str | Path) -> Recording:
    """Read a rollout trace file's skin and events; the label defaults to the file name."""
    path = Path(npz_path)
    with np.load(path, allow_pickle=False) as data:
        if "time" not in data.files:
            raise KeyError(f"{path}: no 'time' array; keys are {sorted(data.files)}")
        frames = {k[len(TACTILE_PREFIX):]: data[k] for k in data.files
                  if k.startswith(TACTILE_PREFIX)}
        if not frames:
            raise KeyError(f"{path}: no '{TACTILE_PREFIX}<device>' arrays; keys are "
                           f"{sorted(data.files)}")
        events = json.loads(str(data["events"])) if "events" in data.files else []
        label = str(data["label"]) if "label" in data.files else path.stem
        time = data["time"].astype(np.float64)
    for dev, raw in frames.items():
        if raw.ndim != 2 or len(raw) != len(time):
            raise ValueError(f"{path}: '{TACTILE_PREFIX}{dev}' expected shape ({len(time)}, C), "
                             f"got {raw.shape}")
    return Recording(label, time, frames, normalise_events(events))


def was_touched(rec: Recording, counts: float = TOUCH_COUNTS, baseline_frames: int = 10) -> bool:
    """Whether any taxel rose `counts` above its episode baseline (the mean of the first
    `baseline_frames` frames) at some point: a rollout worth drawing a contact figure of."""
    return any((np.asarray(raw, np.float32) - estimate_baseline(raw, baseline_frames)).max()
               > counts for raw in rec.frames.values())
