"""`univlat viz DATASET --episode N`: one recorded episode in rerun: its cameras, state,
actions, task events and the skin as a body map, on `frame_index` and `timestamp`."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from univlat.serve.schema import IMAGE as IMAGE_PREFIX  # the recording keys
from univlat.serve.schema import TACTILE as TACTILE_PREFIX
from univlat.tactile.layout import SkinLayout, jq_garment
from univlat.viz.skin_view import SkinGrids, standing_body_points
from univlat.viz.touch_log import TouchLog

log = logging.getLogger(__name__)


def _names(feature: dict | None) -> list[str] | None:
    names = (feature or {}).get("names")
    if isinstance(names, dict):  # {"motors": [...]} in some LeRobot datasets
        names = next(iter(names.values()), None)
    return [str(n) for n in names] if isinstance(names, list) else None


def _frame_range(frames: tuple[int, int | None] | None, n: int, name: str) -> tuple[int, int]:
    if frames is None:
        return 0, n
    start, stop = frames[0], n if frames[1] is None else frames[1]
    if not 0 <= start < stop <= n:
        raise ValueError(f"--frames: {name} has frames 0..{n}; got {start}:{frames[1] or ''}")
    return start, stop


def log_dataset_episode(root: str | Path, episode: int, layout: SkinLayout | None = None,
                        save: str | Path | None = None, connect: str | None = None,
                        spawn: bool = False, deadband: float = 2.0, baseline_frames: int = 10,
                        progress: bool = True, frames: tuple[int, int | None] | None = None
                        ) -> dict[str, Any]:
    """Log episode `episode` (its position in the dataset) of the LeRobot dataset at `root`;
    `frames` (start, stop) logs only that part (the skin baseline still from the episode's
    first frames). Returns what was logged (frames, cameras, skin devices, events)."""
    from univlat.data.lerobot import LeRobotDataset
    from univlat.eval.contact import dataset_events

    layout = layout or jq_garment()
    ds = LeRobotDataset(root)
    if not 0 <= episode < len(ds.episodes):
        raise IndexError(f"{root}: episode {episode} out of range; it has {len(ds.episodes)}")
    views = [k.removeprefix(IMAGE_PREFIX) for k in ds.video_keys if k.startswith(IMAGE_PREFIX)]
    views += [k.removeprefix(IMAGE_PREFIX) for k, f in ds.features.items()
              if k.startswith(IMAGE_PREFIX) and f.get("dtype") == "image"]
    devices = [k.removeprefix(TACTILE_PREFIX) for k in ds.features
               if k.startswith(TACTILE_PREFIX)]
    skin = bool(devices)
    if skin:
        missing = sorted(set(layout.device_names) - set(devices))
        if missing:
            raise KeyError(f"{root}: layout {layout.name!r} needs skin devices {missing}; the "
                           f"dataset has {devices}")
    keys = ["timestamp", "frame_index",
            *(k for k in ("observation.state", "action") if k in ds.features),
            *(TACTILE_PREFIX + d for d in (layout.device_names if skin else ())),
            *(IMAGE_PREFIX + v for v in views)]
    arrays = ds.load_episode(episode, keys)
    n = len(arrays["timestamp"])
    ep = ds.episodes[episode]
    task = ep.tasks[0] if ep.tasks else ""
    name = f"{Path(root).name} episode {ep.index}"
    body = standing_body_points(layout) if skin else None
    out = TouchLog.open(layout, views, name=name, save=save, connect=connect, spawn=spawn,
                        state_names=_names(ds.feature("observation.state")), body=body)
    grids = (SkinGrids(layout, deadband, baseline_frames).episode(
        {d: arrays[TACTILE_PREFIX + d] for d in layout.device_names}) if skin else None)
    start, stop = _frame_range(frames, n, name)
    events = dataset_events(root, episode)
    times = arrays["timestamp"].astype(np.float64)
    events = [e for e in events if e[0] >= times[start]]
    next_event = 0
    for i in tqdm(range(start, stop), desc=f"rerun {name}", unit="frame",
                  disable=not progress, leave=False):
        out.set_time(int(arrays["frame_index"][i]), float(times[i]))
        if i == start and task:
            out.event("task", f"task: {task}")
        while next_event < len(events) and events[next_event][0] <= times[i]:
            out.event("task", events[next_event][1])
            next_event += 1
        out.cameras({v: arrays[IMAGE_PREFIX + v][i] for v in views})
        out.vectors(arrays.get("observation.state", [None] * n)[i],
                    arrays.get("action", [None] * n)[i])
        if grids is not None:
            out.skin([g[i] for g in grids])
    out.close()
    summary = {"frames": stop - start, "cameras": views, "skin": devices, "events": len(events),
               "task": task, "body_3d": body is not None}
    log.info("rerun: %s, %d frames, cameras %s, skin %s%s", name, stop - start, views, devices,
             f" -> {save}" if save else "")
    return summary
