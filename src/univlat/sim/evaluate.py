"""Closed-loop evaluation: success rate, stage score, a per-episode log and an image strip.

Episodes run in worker processes, each holding one simulator and (for a checkpoint) one policy
copy on the CPU with a single intra-op thread, so two workers use two cores without fighting.
`policy` is a checkpoint directory or one of the built-in controllers (`expert`, `stand`,
`walk`, `random`), which is how a task's success check is audited.
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from univlat.data.rollout_trace import write_rollout

log = logging.getLogger(__name__)
BUILTIN = ("expert", "expert-chunked", "expert-dart", "stand", "walk", "random")
EVAL_SEED = 100_000  # evaluation seeds never overlap recording seeds (0, 1, ...)


@dataclass
class EvalSettings:
    task: str = "backtap"
    episodes: int = 10
    seed: int = EVAL_SEED
    workers: int = 2
    execute: int | None = None  # tokens played per predicted chunk (None: the task's own)
    camera_size: tuple[int, int] = (64, 64)
    strip_every_s: float = 3.0  # snapshot period of the image strip (first episode)
    progress: bool = True
    seeds: tuple[int, ...] | None = None  # explicit episode seeds (overrides seed/episodes)
    traces: bool = False  # write traces/episode_<seed>.npz: raw skin at 100 Hz + task events
    # with traces: only episodes whose seed is below seed + trace_first (None: all), so a
    # resumed run traces the same episodes
    trace_first: int | None = None
    dart_noise: float = 0.05  # expert-dart: the DART noise std its recording would use
    # makes each worker's episode observer (a viewer: univlat.viz.live.SimEpisodeViz, built
    # by the CLI; picklable for the worker processes); None: no viewer
    viz: Callable[[], Any] | None = None

    def episode_seeds(self) -> list[int]:
        return list(self.seeds) if self.seeds is not None else [self.seed + i
                                                                 for i in range(self.episodes)]


_WORKER: dict[str, Any] = {}


def _controller(policy: str, execute: int, dart_noise: float = 0.05):
    from univlat.sim.rollout import (
        ChunkedExpertController,
        DartExpertController,
        ExpertController,
        trivial_controllers,
    )

    if policy == "expert":
        return ExpertController()
    if policy == "expert-dart":
        return DartExpertController(dart_noise)
    if policy == "expert-chunked":
        return ChunkedExpertController(execute)
    if policy in BUILTIN:
        return trivial_controllers()[policy]
    import torch

    from univlat.model.inference import ChunkPredictor
    from univlat.sim.policy_control import PolicyController

    torch.set_num_threads(1)
    return PolicyController(ChunkPredictor.from_checkpoint(policy), execute=execute)


def _task_execute(task: str) -> int:
    from univlat.sim.tasks import make_task

    return make_task(task).execute_tokens


def _init_worker(policy: str, s: EvalSettings) -> None:
    from univlat.sim.env import G1SkinEnv, SimSettings
    from univlat.sim.tasks import make_task

    _WORKER["controller"] = _controller(policy, s.execute or _task_execute(s.task),
                                        s.dart_noise)
    _WORKER["env"] = G1SkinEnv(make_task(s.task), SimSettings(camera_size=s.camera_size))
    _WORKER["viz"] = None
    if s.viz is not None:
        viz = s.viz()
        _WORKER["viz"] = viz
        if hasattr(_WORKER["controller"], "on_event"):
            _WORKER["controller"].on_event = viz.event


def _run(seed: int, snapshot_every: float, trace_dir: str | None) -> dict[str, Any]:
    from univlat.sim.record import task_events
    from univlat.sim.rollout import run_episode

    env, ctrl = _WORKER["env"], _WORKER["controller"]
    t0 = time.perf_counter()
    rec = run_episode(env, ctrl, seed, snapshot_every=snapshot_every,
                      observer=_WORKER.get("viz"))
    row = {"seed": seed, **rec.result.to_dict(), "steps": rec.steps,
           "sim_seconds": rec.steps / 50, "wall_seconds": time.perf_counter() - t0,
           "params": rec.params}
    if getattr(ctrl, "inference_seconds", None):
        row["inference_ms_mean"] = 1000 * float(np.mean(ctrl.inference_seconds))
    if hasattr(ctrl, "chunks"):
        row["chunks"], row["chunks_rejected"] = ctrl.chunks, ctrl.chunks_rejected
    events = task_events(env)
    if events:
        row["events"] = events
    if trace_dir is not None:
        row["trace"] = str(write_trace(Path(trace_dir) / f"episode_{seed}.npz", env, events,
                                       rec.states, rec.base_poses))
    return {"row": row, "snapshots": rec.snapshots, "notes": rec.snapshot_notes}


def _traced(seed: int, s: EvalSettings) -> bool:
    return s.trace_first is None or seed < s.seed + s.trace_first


def write_trace(path: Path, env: Any, events: list[list], states: np.ndarray | None = None,
                 base_poses: np.ndarray | None = None) -> Path:
    """The rollout's raw skin stream (100 Hz), task events and, per control step, the proprio
    the policy saw and the true base pose: a `univlat.data.rollout_trace` file for the
    contact-dynamics plots, body maps and `univlat sim drift`."""
    frames = {dev: np.stack([f[dev] for f in env.skin_frames]) for dev in env.skin_frames[0]}
    return write_rollout(path, env.skin_times, frames, events, task=env.task.name,
                         extra={"state": states, "base_pose": base_poses})


def save_strip(snapshots: list[np.ndarray], path: Path, notes: list[dict[str, Any]],
               header: str, success: bool) -> Path:
    """Snapshots side by side, telling the episode: a header with the task, episode and outcome
    (the failure reason), each tile's time and, outlined, the skin devices touched then."""
    from PIL import Image, ImageDraw, ImageFont

    h, w = snapshots[0].shape[:2]
    bar = 30
    strip = Image.new("RGB", (w * len(snapshots), h + bar), (24, 24, 24))
    big, small = ImageFont.load_default(size=18), ImageFont.load_default(size=14)
    ImageDraw.Draw(strip).text((8, 5), header, font=big,
                               fill=(120, 220, 120) if success else (240, 110, 100))
    for i, snap in enumerate(snapshots):
        tile = Image.fromarray(snap)
        draw = ImageDraw.Draw(tile)
        note = notes[i] if i < len(notes) else {}
        draw.text((6, 4), f"t = {note.get('t', 0.0):.0f} s", font=big, fill=(255, 255, 255),
                  stroke_width=2, stroke_fill=(0, 0, 0))
        touched = note.get("touched") or []
        if touched:
            draw.rectangle((0, 0, w - 1, h - 1), outline=(255, 160, 0), width=4)
            draw.text((6, h - 22), "touch: " + ", ".join(d.replace("_", " ") for d in touched),
                      font=small, fill=(255, 190, 60), stroke_width=2, stroke_fill=(0, 0, 0))
        strip.paste(tile, (i * w, bar))
    tmp = path.with_name(f".{path.stem}.tmp.png")
    strip.save(tmp)
    os.replace(tmp, path)
    return path


def strip_header(task: str, policy: str, row: dict[str, Any]) -> str:
    outcome = "success" if row.get("success") else f"FAILED ({row.get('reason', '?')})"
    return f"{task}, episode {row.get('seed')}, {Path(policy).name}: {outcome}"


def evaluate(policy: str, out_dir: str | Path, s: EvalSettings,
             on_episode: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Run the episodes of `s.task`; write episodes.jsonl, summary.json, strip.png.

    `on_episode(row)` is called in this process as each episode finishes (in completion
    order), so a caller can log results as they come and resume after an interruption."""
    if policy not in BUILTIN and not Path(policy).exists():
        raise FileNotFoundError(f"policy {policy!r}: not a checkpoint directory nor one of "
                                f"{BUILTIN}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    seeds = s.episode_seeds()
    if not seeds:
        raise ValueError("evaluate: no episodes to run")
    trace_dir = str(out / "traces") if s.traces else None
    rows: dict[int, dict] = {}
    first_snaps: list[np.ndarray] = []
    first_notes: list[dict[str, Any]] = []
    bar = tqdm(total=len(seeds), desc=f"eval {s.task}", unit="ep", disable=not s.progress)
    with ProcessPoolExecutor(max(1, min(s.workers, len(seeds))), mp_context=get_context("spawn"),
                             initializer=_init_worker, initargs=(policy, s)) as pool:
        futures = {pool.submit(_run, seed, s.strip_every_s if i == 0 else 0.0,
                               trace_dir if _traced(seed, s) else None): i
                   for i, seed in enumerate(seeds)}
        for fut in as_completed(futures):
            res = fut.result()
            rows[futures[fut]] = res["row"]
            if futures[fut] == 0:
                first_snaps, first_notes = res["snapshots"], res["notes"]
            if on_episode is not None:
                on_episode(res["row"])
            bar.update(1)
            bar.set_postfix(success=f"{sum(r['success'] for r in rows.values())}/{len(rows)}")
    bar.close()
    ordered = [rows[i] for i in sorted(rows)]
    with (out / "episodes.jsonl").open("w") as f:
        for r in ordered:
            f.write(json.dumps(r) + "\n")
    summary = {"task": s.task, "policy": policy, "episodes": len(ordered),
               "execute": s.execute or _task_execute(s.task),
               "successes": int(sum(r["success"] for r in ordered)),
               "success_rate": float(np.mean([r["success"] for r in ordered])),
               "stage_score": 100.0 * float(np.mean([r["stage_score"] for r in ordered])),
               "failure_reasons": sorted({r["reason"] for r in ordered if not r["success"]})}
    if any("chunks" in r for r in ordered):
        summary["chunks"] = int(sum(r.get("chunks", 0) for r in ordered))
        summary["chunks_rejected"] = int(sum(r.get("chunks_rejected", 0) for r in ordered))
    if first_snaps:
        summary["strip"] = str(save_strip(first_snaps, out / "strip.png", first_notes,
                                          strip_header(s.task, policy, ordered[0]),
                                          bool(ordered[0]["success"])))
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    log.info("%s / %s: %d/%d successful", s.task, policy, summary["successes"], len(ordered))
    return summary
