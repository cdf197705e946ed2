"""Scripted demonstrations -> a LeRobot v3.0 dataset with exactly the keys of a real recording.

Episodes run in parallel worker processes (one simulator each); the parent writes them in seed
order through the atomic LeRobot writer, so a failed or interrupted recording leaves nothing
half-written. Only episodes the expert completes successfully are kept (the paper's retained
demonstrations); seeds are drawn until `episodes` are kept or `max_attempts` are spent.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from contextlib import closing
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from univlat.data.lerobot import DatasetError
from univlat.data.lerobot_writer import LeRobotWriter
from univlat.data.modality import g1_modality
from univlat.sim.env import CONTROL_HZ, VIEW_NAMES, G1SkinEnv, SimSettings
from univlat.sim.rollout import DartExpertController, ExpertController, run_episode
from univlat.sim.tasks import make_task
from univlat.tactile.layout import jq_garment
from univlat.tactile.preprocess import latest_sample_index

log = logging.getLogger(__name__)
STATE_KEY, ACTION_KEY = "observation.state", "action"
TOKEN_KEY = "action.motion_token"  # the rollout frames' key; the `action` column's one slice


@dataclass
class RecordSettings:
    task: str = "backtap"
    episodes: int = 20
    seed: int = 0
    workers: int = 2
    camera_size: tuple[int, int] = (64, 64)
    codec: str = "libsvtav1"
    max_attempts: int | None = None  # default: 2 x episodes
    progress: bool = True
    sim: dict[str, Any] = field(default_factory=dict)  # extra SimSettings fields
    # DART: OU noise (std, in command units) added to what the expert executes while its clean
    # decision is recorded; 0 records the expert as it is
    dart_noise: float = 0.0
    dart_tau: float = 0.5


def episode_arrays(task: str, seed: int, camera_size: tuple[int, int],
                   sim: dict[str, Any] | None = None, dart: tuple[float, float] = (0.0, 0.5)
                   ) -> dict[str, Any]:
    """Run the expert once (with DART noise (sigma, tau) if sigma > 0); per-frame arrays on
    the 50 Hz grid (skin resampled from 100 Hz by latest sample, as the real recorder does),
    plus the verdict."""
    env = G1SkinEnv(make_task(task).demonstration_task(),
                    SimSettings(camera_size=camera_size, **(sim or {})))
    controller = DartExpertController(*dart) if dart[0] > 0 else ExpertController()
    try:
        rec = run_episode(env, controller, seed, keep_frames=True)
    finally:
        env.close()
    frames = rec.frames
    grid = np.arange(len(frames)) / CONTROL_HZ
    idx, _ = latest_sample_index(rec.skin_times, grid)
    out: dict[str, Any] = {
        STATE_KEY: np.stack([f[STATE_KEY] for f in frames]).astype(np.float32),
        ACTION_KEY: np.stack([f[TOKEN_KEY] for f in frames]).astype(np.float32),
        **{f"observation.tactile.{d}": np.stack([rec.skin_frames[i][d] for i in idx])
           for d in rec.skin_frames[0]},
        **{f"observation.images.{v}": np.stack([f[f"observation.images.{v}"] for f in frames])
           for v in VIEW_NAMES},
    }
    return {"seed": seed, "success": rec.result.success, "reason": rec.result.reason,
            "params": rec.params, "instruction": env.task.instruction, "arrays": out,
            "events": task_events(env), "base_pose": pose_track(rec.base_poses),
            "dart_push": env.task.dart_push_setting() if dart[0] > 0 else None}


POSE_TRACK_HZ = 10


def pose_track(poses: np.ndarray) -> list[list[float]]:
    """The true base pose (x, y, yaw) at 10 Hz, mm / mrad resolution: kept beside a sim
    recording (never in its features) so a rollout's path can be set against the
    demonstrations' (`univlat sim drift`)."""
    step = CONTROL_HZ // POSE_TRACK_HZ
    return np.round(poses[::step].astype(float), 3).tolist()


def task_events(env: G1SkinEnv) -> list[list]:
    """[[t, name], ...] of the task's logged events (Basket Loading's placements, handover and
    removal), for aligning skin traces with them; [] for tasks that log none."""
    return [[float(t), str(name)] for t, name in getattr(env.task, "events", [])]


def _features(first: dict[str, np.ndarray]) -> dict[str, dict]:
    feats = {}
    for key, arr in first.items():
        if key.startswith("observation.images."):
            feats[key] = {"dtype": "video", "shape": list(arr.shape[1:]),
                          "names": ["height", "width", "channel"]}
        else:
            feats[key] = {"dtype": str(arr.dtype), "shape": list(arr.shape[1:]), "names": None}
    return feats


def _modality(first: dict[str, np.ndarray]) -> dict:
    prefix = "observation.tactile."
    return g1_modality(VIEW_NAMES, [k.removeprefix(prefix) for k in first
                                    if k.startswith(prefix)])


def _dart(s: RecordSettings) -> tuple[float, float]:
    return (s.dart_noise, s.dart_tau)


def _worker_init() -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")  # one simulator per core


def _episodes(s: RecordSettings, seeds: list[int]) -> Iterator[dict[str, Any]]:
    """Expert episodes in seed order; in this process for one worker, else a spawn pool."""
    if s.workers <= 1:
        for seed in seeds:
            yield episode_arrays(s.task, seed, s.camera_size, s.sim, _dart(s))
        return
    with ProcessPoolExecutor(s.workers, mp_context=get_context("spawn"),
                             initializer=_worker_init) as pool:
        window = 2 * s.workers  # bounded look-ahead: memory stays at a few episodes
        futures = [pool.submit(episode_arrays, s.task, seed, s.camera_size, s.sim, _dart(s))
                   for seed in seeds[:window]]
        nxt = window
        try:
            while futures:
                ep = futures.pop(0).result()
                if nxt < len(seeds):
                    futures.append(pool.submit(episode_arrays, s.task, seeds[nxt],
                                               s.camera_size, s.sim, _dart(s)))
                    nxt += 1
                yield ep
        finally:  # the consumer stopped early (enough kept, or an error): drop queued work
            for fut in futures:
                fut.cancel()


def record_dataset(out: str | Path, s: RecordSettings) -> dict[str, Any]:
    """Record `s.episodes` successful expert demonstrations of `s.task` into `out`."""
    out = Path(out)
    if out.exists():
        raise FileExistsError(f"{out}: already exists; refusing to overwrite a dataset")
    attempts = s.max_attempts or 2 * s.episodes
    seeds = list(range(s.seed, s.seed + attempts))
    kept, rejected = [], []
    pushes: list[dict[str, Any] | None] = []  # each kept episode's `Task.dart_push_setting`
    writer: LeRobotWriter | None = None
    bar = tqdm(total=s.episodes, desc=f"recording {s.task}", unit="ep", disable=not s.progress)
    try:
        with closing(_episodes(s, seeds)) as stream:
            for ep in stream:  # in seed order: the dataset does not depend on timing
                if not ep["success"]:
                    rejected.append({"seed": ep["seed"], "reason": ep["reason"]})
                    continue
                if writer is None:
                    writer = LeRobotWriter(out, CONTROL_HZ, _features(ep["arrays"]),
                                           codec=s.codec, modality=_modality(ep["arrays"]))
                writer.add_episode(ep["arrays"], ep["instruction"])
                pushes.append(ep["dart_push"])
                kept.append({"seed": ep["seed"], "params": ep["params"],
                             "events": ep["events"], "base_pose": ep["base_pose"]})
                bar.update(1)
                if len(kept) >= s.episodes:
                    break
        if writer is None:
            raise DatasetError(f"task {s.task!r}: the expert succeeded in none of {attempts} "
                               f"attempts; nothing written")
        if len(kept) < s.episodes:
            log.warning("%s: only %d of %d demonstrations succeeded in %d attempts", s.task,
                        len(kept), s.episodes, attempts)
        if any(p != pushes[0] for p in pushes):  # a worker process saw another task setting
            raise DatasetError(f"task {s.task!r}: the episodes were recorded with different "
                               f"DART pushes {sorted({json.dumps(p) for p in pushes})}; nothing "
                               "written")
        writer.finalize()
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    finally:
        bar.close()
    summary = {"task": s.task, "seed": s.seed, "kept": len(kept), "rejected": rejected,
               "dart": {"sigma": s.dart_noise, "tau": s.dart_tau, "push": pushes[0]}
               if s.dart_noise else None,
               "pose_track_hz": POSE_TRACK_HZ, "episodes": kept, "layout": jq_garment().name,
               "episode_events": [k["events"] for k in kept]}  # in dataset episode order
    (out / "meta" / "sim_recording.json").write_text(json.dumps(summary, indent=2))
    return summary


def check_recording(data: Path, task: str, demos: int, seed: int = 0,
                    dart_noise: float = 0.0, dart_push: dict[str, Any] | None = None) -> None:
    """A dataset left by an earlier run is reused only if it holds what this run asks for
    (`dart_push`: the task's `dart_push_setting`, for a DART recording)."""
    meta = data / "meta" / "sim_recording.json"
    if not meta.exists():
        raise ValueError(f"{data}: exists but was not recorded by `univlat sim record` "
                         f"(no {meta.name}); use another --out")
    rec = json.loads(meta.read_text())
    held = rec.get("seed", 0)  # recordings from before the seed was noted used 0
    if rec.get("task") != task or rec.get("kept") != demos or held != seed:
        raise ValueError(f"{data}: holds {rec.get('kept')} demonstrations of "
                         f"{rec.get('task')!r} from recording seed {held}, this run asks for "
                         f"{demos} of {task!r} from seed {seed}; use another --out or the "
                         "same --demos and --record-seed")
    held_sigma = (rec.get("dart") or {}).get("sigma", 0.0)
    if held_sigma != dart_noise:
        raise ValueError(f"{data}: recorded with DART noise sigma {held_sigma}, this run asks "
                         f"for {dart_noise}; use another --out or the same --dart-noise")
    held_push = (rec.get("dart") or {}).get("push")  # older recordings pushed nothing
    if dart_noise and held_push != dart_push:
        raise ValueError(f"{data}: recorded with the DART push {held_push}, this run asks for "
                         f"{dart_push}; use another --out")
