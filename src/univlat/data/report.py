"""Dataset statistics (the paper's "Retained demonstrations" table), validation, export."""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from univlat.data.checks import UnwiredTally, episode_problems, numeric_keys
from univlat.data.episodes import Episode
from univlat.data.lerobot import DatasetError, LeRobotDataset
from univlat.data.lerobot_source import DatasetKeys, check_dataset, image_keys
from univlat.data.lerobot_writer import LeRobotWriter
from univlat.data.modality import SONIC_STATE_GROUPS, g1_modality, slices
from univlat.data.synthetic import raw_skin_frames
from univlat.tactile.layout import SkinLayout


def _duration(seconds: float) -> str:
    s = round(seconds)
    h, m, s = s // 3600, s % 3600 // 60, s % 60
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


def recorded_task(root: str | Path) -> str | None:
    """The simulator task a dataset was recorded from (`meta/sim_recording.json`), if any."""
    meta = Path(root) / "meta" / "sim_recording.json"
    if not meta.is_file():
        return None
    try:
        return json.loads(meta.read_text()).get("task")
    except (OSError, ValueError):
        return None


def task_label(instruction: str, max_chars: int = 48) -> str:
    """A table cell for a task known only by its instruction: the instruction, shortened."""
    text = " ".join(instruction.split())
    return text if len(text) <= max_chars else text[:max_chars - 1].rstrip() + "\u2026"


def dataset_table(roots: Sequence[str | Path], titles: Mapping[str, str] | None = None) -> str:
    """Episodes, frames and duration per task, with a total row (Markdown). A simulator
    recording is named by its task (`titles` maps task ids to names, e.g. 'Back-Tap Walking');
    any other dataset by its instruction, shortened."""
    per_task: dict[str, list[int]] = defaultdict(lambda: [0, 0])
    fps_seen = set()
    for root in roots:
        ds = LeRobotDataset(root)
        fps_seen.add(ds.fps)
        sim_task = recorded_task(root)
        for ep in ds.episodes:
            if sim_task is not None:
                task = (titles or {}).get(sim_task, sim_task)
            else:
                task = task_label(ep.tasks[0]) if ep.tasks else Path(root).name
            per_task[task][0] += 1
            per_task[task][1] += ep.length
    fps = fps_seen.pop() if len(fps_seen) == 1 else None
    lines = ["| Task | Episodes | Frames | Duration |", "|---|---:|---:|---:|"]
    total = [0, 0]
    for task, (n, frames) in sorted(per_task.items()):
        dur = _duration(frames / fps) if fps else "n/a"
        lines.append(f"| {task} | {n} | {frames:,} | {dur} |")
        total[0] += n
        total[1] += frames
    dur = _duration(total[1] / fps) if fps else "n/a (mixed fps)"
    lines.append(f"| **Total** | {total[0]} | {total[1]:,} | {dur} |")
    return "\n".join(lines)


def validate_dataset(root: str | Path, layout: SkinLayout, keys: DatasetKeys | None = None,
                     state_dim: int = 46, action_dim: int = 64, deadband: float = 2.0,
                     warnings: list[str] | None = None) -> list[str]:
    """Every problem found, each naming file, episode and key; empty when the dataset is fine.

    Reads every feature of every episode: numbers must be finite, cameras must have the size
    info.json declares, task indices must exist, tokens must pass the deployment bound.
    Warnings (touch on channels the layout does not wire) go to `warnings` when given."""
    keys = keys or DatasetKeys()
    try:
        ds = LeRobotDataset(root)
    except DatasetError as err:
        return [str(err)]
    problems = check_dataset(ds, layout, keys, state_dim, action_dim)
    if problems:
        return problems
    try:
        tasks = ds.task_table()
    except DatasetError as err:
        return [str(err)]
    want = [*numeric_keys(ds), *image_keys(ds)]
    if keys.action not in want:  # a modality slice: read too, for the token bound
        want.append(keys.action)
    unwired = UnwiredTally(layout, deadband, keys.baseline_frames)
    for i, ep in enumerate(ds.episodes):
        try:
            arrays = ds.load_episode(i, want)
        except Exception as err:  # report and go on: the user wants every problem at once
            problems.append(str(err) if isinstance(err, DatasetError)
                            else f"{ds.root}: episode {ep.index}: {err}")
            continue
        problems += episode_problems(ds, ep, arrays, action_key=keys.action,
                                     task_count=None if tasks is None else len(tasks))
        if ep.length < 8:
            problems.append(f"{ds.root}: episode {ep.index}: only {ep.length} frames")
        unwired.add({d: arrays[keys.tactile(d)] for d in layout.device_names})
    if warnings is not None:
        warnings += unwired.warnings(str(ds.root))
    return problems


def episodes_to_lerobot(episodes: Sequence[Episode], out: str | Path, layout: SkinLayout,
                        fps: int = 50, codec: str = "libsvtav1", seed: int = 0) -> Path:
    """Write episodes (with region features) as a LeRobot v3.0 dataset of raw skin counts,
    stereo views and motion tokens: the keys of a real G1 recording."""
    rng = np.random.default_rng(seed)
    first = episodes[0]
    V = first.images.shape[1]
    H, W = first.images.shape[2:4]
    features = {
        "observation.state": {"dtype": "float32", "shape": [first.state.shape[1]],
                              "names": None},
        "action": {"dtype": "float32", "shape": [first.action.shape[1]], "names": None},
        **{f"observation.tactile.{d.name}": {"dtype": "uint8", "shape": [d.channels],
                                             "names": None} for d in layout.devices},
        **{f"observation.images.ego_view_{side}": {"dtype": "video", "shape": [H, W, 3],
                                                   "names": ["height", "width", "channel"]}
           for side in ("left", "right")[:V]},
    }
    views = [f"ego_view_{side}" for side in ("left", "right")[:V]]
    modality = g1_modality(views, layout.device_names,
                           action_groups=(("motion_token", first.action.shape[1]),))
    if first.state.shape[1] != sum(w for _, w in SONIC_STATE_GROUPS):
        modality["state"] = slices([("state", first.state.shape[1])])
    writer = LeRobotWriter(out, fps, features, codec=codec, modality=modality)
    try:
        for ep in episodes:
            raw = raw_skin_frames(ep.tactile, layout, rng=rng)
            frames = {"observation.state": ep.state, "action": ep.action,
                      **{f"observation.tactile.{k}": v for k, v in raw.items()},
                      **{f"observation.images.ego_view_{side}": ep.images[:, v]
                         for v, side in enumerate(("left", "right")[:V])}}
            writer.add_episode(frames, ep.instruction)
        return writer.finalize()
    except BaseException:
        writer.abort()
        raise
