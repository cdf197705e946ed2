"""`univlat experiment`: tasks x variants x seeds -> demonstrations, training, closed-loop
rollouts, one JSON line per rollout in `results.jsonl`.

Resumable at every level: a task's recorded dataset is reused (if it holds what is asked), a
trained checkpoint is reused, and only rollouts missing from the results file are run, so an
interrupted experiment picks up where it stopped without repeating a finished rollout.

Profiles: `quick` (CPU, about 16 minutes: Back-Tap, three main variants, one seed, 10
rollouts) and `full` (the paper's protocol: five tasks x the four main variants at 20 rollouts,
the three ablations on Table Sweeping and Back-Tap at 10, and the from-scratch Diffusion Policy
baseline, whose chunks the validity check screens as on the robot).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from univlat.config import backbone_kind_for, make_config
from univlat.data.windows import WindowDataset
from univlat.eval.results import ResultsLog, rollout_key
from univlat.eval.tables import ABLATION_VARIANTS, MAIN_VARIANTS
from univlat.model.backbone import build_backbone
from univlat.sim.evaluate import EVAL_SEED, EvalSettings, evaluate
from univlat.tactile.layout import jq_garment
from univlat.train.inputs import layout_overrides, lerobot_training_inputs
from univlat.train.trainer import RunSettings, train_policy

log = logging.getLogger(__name__)
ALL_TASKS = ("backtap", "sweeping", "basket", "hugging", "cleanup")


@dataclass(frozen=True)
class Cell:
    task: str
    variant: str
    seed: int  # training seed
    episodes: int  # closed-loop rollouts


@dataclass
class ExperimentSettings:
    out_dir: Path = Path("runs/experiment")
    cells: tuple[Cell, ...] = ()
    demos: int = 12
    steps: int = 3600
    batch_size: int = 16
    lr: float = 3e-4
    preset: str = "tiny"
    backbone: str = "embedded"
    workers: int = 2
    traces: bool = True  # raw skin + events per rollout, for contact-dynamics plots
    progress: bool = True
    timings: dict[str, float] = field(default_factory=dict)

    @classmethod
    def quick(cls, tasks=("backtap",), variants=("no_tactile", "tactile_no_pred", "univlat"),
              seeds=(42,), episodes: int = 10, **kw: Any) -> ExperimentSettings:
        cells = tuple(Cell(t, v, s, episodes) for t in tasks for v in variants for s in seeds)
        return cls(cells=cells, **kw)

    @classmethod
    def full(cls, tasks=ALL_TASKS, seeds=(42,), episodes: int = 20, ablation_episodes: int = 10,
             baseline: bool = True, **kw: Any) -> ExperimentSettings:
        cells = [Cell(t, v, s, episodes) for t in tasks for v in MAIN_VARIANTS for s in seeds]
        cells += [Cell(t, v, s, ablation_episodes) for t in ("sweeping", "backtap")
                  if t in tasks for v in ABLATION_VARIANTS if v != "univlat" for s in seeds]
        if baseline:
            cells += [Cell(t, "diffusion_policy", s, ablation_episodes) for t in tasks
                      for s in seeds]
        base = {"demos": 50, "steps": 10000, "batch_size": 32}
        return cls(cells=tuple(cells), **{**base, **kw})


def record_or_reuse(data: Path, task: str, demos: int, workers: int, progress: bool) -> Path:
    from univlat.sim.record import RecordSettings, check_recording, record_dataset

    if (data / "meta" / "info.json").exists():
        check_recording(data, task, demos)
    else:
        record_dataset(data, RecordSettings(task=task, episodes=demos, seed=0,
                                            workers=workers, progress=progress))
    return data


def train_or_reuse(cfg, inputs, run_dir: Path, progress: bool) -> Path:
    """Train `cfg` on inputs() = (episodes, normaliser) into run_dir; reuse its final
    checkpoint (then the inputs are never loaded)."""
    ckpt = run_dir / f"checkpoint-{cfg.optim.steps:07d}"
    if not ckpt.exists():
        episodes, normalizer = inputs()
        dataset = WindowDataset(episodes, history=cfg.tactile.history,
                                horizon=cfg.prediction.horizon, chunk=cfg.head.action_horizon,
                                normalizer=normalizer)
        train_policy(cfg, dataset, normalizer,
                     RunSettings(out_dir=run_dir, log_every=50, save_every=cfg.optim.steps,
                                 keep_last=1, progress=progress, tensorboard=False))
    return ckpt


def rollout_record(cell: Cell, backbone: str, ckpt: Path, row: dict[str, Any]) -> dict:
    rec = {"task": cell.task, "variant": cell.variant, "backbone": backbone, "seed": cell.seed,
           "checkpoint": str(ckpt), "episode": row["seed"], "success": bool(row["success"]),
           "stages": row.get("stages", {}), "stage_score": row.get("stage_score"),
           "reason": row.get("reason", ""), "metrics": row.get("metrics", {}),
           "timings": {k: row[k] for k in ("wall_seconds", "sim_seconds", "inference_ms_mean")
                       if k in row}}
    for k in ("chunks", "chunks_rejected", "events", "trace"):
        if k in row:
            rec[k] = row[k]
    return rec


def run_experiment(s: ExperimentSettings) -> ResultsLog:
    results = ResultsLog(s.out_dir / "results.jsonl")
    done = results.done_keys()
    layout = jq_garment()
    start = time.time()
    for task in dict.fromkeys(c.task for c in s.cells):
        cells = [c for c in s.cells if c.task == task]
        todo = [c for c in cells if _missing(c, s, done)]
        if not todo:
            log.info("%s: every rollout already in %s", task, results.path)
            continue
        t0 = time.time()
        data = record_or_reuse(s.out_dir / "data" / task, task, s.demos, s.workers, s.progress)
        s.timings[f"{task}/record"] = round(time.time() - t0, 1)
        inputs: dict[str, tuple] = {}  # per backbone kind: episodes + normaliser
        for cell in todo:
            kind = backbone_kind_for(cell.variant, s.backbone)
            cfg = make_config(s.preset, cell.variant, **{
                "backbone.kind": kind, "optim.steps": s.steps, "optim.batch_size": s.batch_size,
                "optim.lr": s.lr, "optim.seed": cell.seed}, **layout_overrides(layout))

            def load(kind=kind, cfg=cfg, data=data, task=task, inputs=inputs) -> tuple:
                if kind not in inputs:
                    t0 = time.time()
                    encoder = build_backbone(cfg.backbone, cfg.head.backbone_embedding_dim)
                    inputs[kind] = lerobot_training_inputs([data], cfg, layout, encoder,
                                                           cache_dir=s.out_dir / "cache",
                                                           progress=s.progress)
                    s.timings[f"{task}/{kind}/load+encode"] = round(time.time() - t0, 1)
                return inputs[kind]

            run_dir = s.out_dir / "runs" / task / cell.variant / f"seed{cell.seed}"
            t0 = time.time()
            ckpt = train_or_reuse(cfg, load, run_dir, s.progress)
            s.timings[f"{task}/{cell.variant}/seed{cell.seed}/train"] = round(time.time() - t0, 1)
            seeds = [e for e in _episode_seeds(cell)
                     if (cell.task, cell.variant, kind, cell.seed, e) not in done]
            t0 = time.time()
            evaluate(str(ckpt), s.out_dir / "eval" / task / cell.variant / f"seed{cell.seed}",
                     EvalSettings(task=task, seeds=tuple(seeds), workers=s.workers,
                                  progress=s.progress, traces=s.traces),
                     on_episode=lambda row, c=cell, k=kind, p=ckpt: results.append(
                         rollout_record(c, k, p, row)))
            s.timings[f"{task}/{cell.variant}/seed{cell.seed}/eval"] = round(time.time() - t0, 1)
    s.timings["total"] = round(time.time() - start, 1)
    return results


def _episode_seeds(cell: Cell) -> list[int]:
    return [EVAL_SEED + i for i in range(cell.episodes)]


def _missing(cell: Cell, s: ExperimentSettings, done: set[tuple]) -> bool:
    kind = backbone_kind_for(cell.variant, s.backbone)
    return any(rollout_key({"task": cell.task, "variant": cell.variant, "backbone": kind,
                            "seed": cell.seed, "episode": e}) not in done
               for e in _episode_seeds(cell))
