"""Per-episode checks of a LeRobot dataset, shared by `univlat data validate` and training.

Both run the same functions on what they read, so a dataset that validates trains, and one
that does not fails in `train` with the very message `data validate` prints, naming the
dataset, episode, frame and key. Problems stop training; warnings (skin contact on channels
the layout does not wire) are logged and printed.
"""

from __future__ import annotations

import numpy as np

from univlat.data.lerobot import EpisodeInfo, LeRobotDataset
from univlat.tactile.layout import SkinLayout
from univlat.tactile.preprocess import estimate_baseline

IMAGE_DTYPES = ("video", "image")
TOKEN_LIMIT = 1.25  # the deployment validity check's bound


def numeric_keys(ds: LeRobotDataset) -> list[str]:
    """Every per-frame numeric feature (not cameras, not strings)."""
    return [k for k, f in ds.features.items()
            if f.get("dtype") not in (*IMAGE_DTYPES, "string")]


def declared_image_shape(feature: dict) -> tuple[int, int, int] | None:
    """(H, W, C) that info.json declares for a camera, whichever axis order it names."""
    shape = [int(v) for v in feature.get("shape", [])]
    if len(shape) != 3:
        return None
    names = [str(n).lower() for n in (feature.get("names") or [])]
    if len(names) == 3 and "height" in names and "width" in names:
        channel = next(i for i, n in enumerate(names) if n not in ("height", "width"))
        return (shape[names.index("height")], shape[names.index("width")], shape[channel])
    if shape[0] in (1, 3) and shape[2] not in (1, 3):  # channel-first without names
        return (shape[1], shape[2], shape[0])
    return (shape[0], shape[1], shape[2])


def episode_problems(ds: LeRobotDataset, ep: EpisodeInfo, arrays: dict[str, np.ndarray],
                     action_key: str | None = None,
                     task_count: int | None = None) -> list[str]:
    """Non-finite numbers, cameras whose frames disagree with info.json, task indices out of
    range and motion tokens beyond the deployment bound, in the arrays read for `ep`."""
    where = f"{ds.root}: episode {ep.index}"
    problems = []
    for key, values in arrays.items():
        feature = ds.feature(key) or {}
        if feature.get("dtype") in IMAGE_DTYPES:
            declared = declared_image_shape(feature)
            got = tuple(values.shape[1:])
            if declared is not None and got != declared:
                problems.append(f"{where}, key {key!r}: frames are {got[0]}x{got[1]}x{got[2]} "
                                f"(H x W x C), meta/info.json declares "
                                f"{declared[0]}x{declared[1]}x{declared[2]}")
            continue
        if values.dtype.kind == "f":
            bad = ~np.isfinite(values)
            if bad.any():
                first = tuple(int(i) for i in np.argwhere(bad)[0])
                channel = f", channel {first[1]}" if len(first) > 1 else ""
                problems.append(f"{where}, key {key!r}: non-finite value {values[first]} at "
                                f"frame {first[0]}{channel} ({int(bad.sum())} in the episode)")
                continue
        if key == "task_index" and task_count is not None and values.size:
            out = (values < 0) | (values >= task_count)
            if out.any():
                t = int(np.argwhere(out)[0][0])
                problems.append(f"{where}, key 'task_index': {int(values[t])} at frame {t} is "
                                f"outside the {task_count} task(s) of meta/tasks")
        if key == action_key and values.size:
            peak = float(np.abs(values).max())
            if peak > TOKEN_LIMIT:
                problems.append(f"{where}, key {key!r}: |token| up to {peak:.2f}, outside the "
                                f"deployment check ({TOKEN_LIMIT})")
    return problems


def unwired_contact(layout: SkinLayout, frames: dict[str, np.ndarray], deadband: float,
                    baseline_frames: int = 10) -> dict[str, tuple[int, int, int]]:
    """Per device: (touch samples on channels no region wires, the number of such channels,
    touch samples on wired channels). Touch there is dropped by the preprocessing, which
    usually means the wrong layout. A sample is touch when it rises above the episode's
    baseline by more than deadband + 5 sigma of the device's noise at rest (sigma from the
    baseline frames, at least one count), so sensor noise alone never counts."""
    out = {}
    for device in layout.devices:
        raw = frames.get(device.name)
        if raw is None:
            continue
        raw = np.asarray(raw, np.float32)
        rest = raw[:baseline_frames]
        sigma = max(float(np.median(rest.std(axis=0))), 1.0)
        wired = np.zeros(raw.shape[1], bool)
        wired[list(layout.valid_channels(device.name))] = True
        touch = (raw - estimate_baseline(raw, baseline_frames)) > deadband + 5 * sigma
        out[device.name] = (int(touch[:, ~wired].sum()), int((~wired).sum()),
                            int(touch[:, wired].sum()))
    return out


class UnwiredTally:
    """Unwired-channel contact summed over a dataset's episodes, then said once."""

    def __init__(self, layout: SkinLayout, deadband: float, baseline_frames: int = 10) -> None:
        self.layout, self.deadband, self.baseline_frames = layout, deadband, baseline_frames
        self.counts: dict[str, list[int]] = {}

    def add(self, frames: dict[str, np.ndarray]) -> None:
        for device, (n, k, w) in unwired_contact(self.layout, frames, self.deadband,
                                                 self.baseline_frames).items():
            total = self.counts.setdefault(device, [0, k, 0])
            total[0] += n
            total[2] += w

    def warnings(self, root: str) -> list[str]:
        return [f"{root}: device {device!r}: {n:,} touch samples on the {k} channel(s)"
                f" the layout does not wire ({w:,} on wired channels): that touch "
                "is dropped; is --layout the garment this dataset was recorded with?"
                for device, (n, k, w) in self.counts.items() if n > 0]
