"""`univlat experiment`: tasks x variants x seeds -> demonstrations, training, closed-loop
rollouts, one JSON line per rollout in `results.jsonl`.

Resumable at every level: a task's recorded dataset is reused (if it holds what is asked), a
trained checkpoint is reused, and only rollouts missing from the results file are run, so an
interrupted experiment picks up where it stopped without repeating a finished rollout.

Profiles: `quick` (CPU, about 16 minutes: Back-Tap, three main variants, one seed, 10
rollouts), `medium` (all five tasks x the four main variants, a second training seed on
Back-Tap, Basket Loading and Hugging, the ablations on Back-Tap and Sweeping; a few hours on 2
CPU cores) and `full` (the paper's protocol: five tasks x the four main variants at 20 rollouts,
the three ablations on Table Sweeping and Back-Tap at 10, and the from-scratch Diffusion Policy
baseline, whose chunks the validity check screens as on the robot).
"""

from __future__ import annotations

import functools
import itertools
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from univlat.config import ConfigError, backbone_kind_for, make_config
from univlat.data.windows import WindowDataset
from univlat.eval.results import ResultsLog, rollout_key
from univlat.eval.tables import ABLATION_VARIANTS, MAIN_VARIANTS
from univlat.model.backbone import build_backbone
from univlat.model.checkpoint_io import latest_checkpoint
from univlat.sim.evaluate import EVAL_SEED, EvalSettings, evaluate
from univlat.sim.tasks import task_chunk_overrides
from univlat.tactile.layout import jq_garment
from univlat.train.inputs import layout_overrides, lerobot_training_inputs
from univlat.train.trainer import RunSettings, train_policy

log = logging.getLogger(__name__)
ALL_TASKS = ("backtap", "sweeping", "basket", "hugging", "cleanup")


#: DART noise of the recordings in the medium and full profiles where the plain expert's do
#: not teach recovery: Table Sweeping's policies lift off or press too hard once a hair off
#: the demonstrations and never recover, Cleanup's (whose first stage is a sweep) wander off
#: (0/10 every variant on plain ones; on DART ones Cleanup's Tactile w/o Prediction reaches
#: stage 0.37). 0.02 is what both experts still succeed under (BENCHMARKS.md). Hugging's
#: at 0.1, where its task lets noise go (the arms on the walk-up, the walk in the embrace:
#: `HumanRobotHugging.dart_weights`): without it a policy's raised arms run off the ring.
#: Cleanup's DART recording overturns the turn to the bin in half its episodes (the task's
#: `ComposedCleanup.overturn`; BENCHMARKS.md, "Cleanup on the overturn recording")
PROFILE_DART = {"sweeping": 0.02, "cleanup": 0.02, "hugging": 0.1}

#: Training steps of the medium profile per task: Back-Tap learns in 3600; Basket and Hugging
#: take 7200; Sweeping and Cleanup 14 400, where twice the training lowers Cleanup's action
#: loss by about a third and takes it past the lift (3-5 of 10 rollouts against 0 of 40), and
#: raises Sweeping's stage score for the tactile variants without visual targets (0.40 to
#: 0.57, 0.28 to 0.50; BENCHMARKS.md, "Cleanup at twice the training", "Why Sweeping fails at
#: the medium scale")
MEDIUM_STEPS = {"backtap": 3600, "sweeping": 14400, "cleanup": 14400}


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
    # per-task training length where it differs from `steps` (the medium profile's contact
    # tasks need twice Back-Tap's: BENCHMARKS.md, "Basket at 7200 steps")
    task_steps: dict[str, int] = field(default_factory=dict)
    batch_size: int = 16
    lr: float | None = None  # None: 3e-4 on the stand-in, a base's own recipe on a base
    preset: str = "tiny"
    backbone: str = "embedded"
    # released (or univlat) GR00T N1.7 / pi0.5 checkpoints: every variant is fine-tuned on each
    # (the cross-backbone comparison); the from-scratch baseline is trained once, as without
    bases: tuple[Path, ...] = ()
    embodiment: str = "unitree_g1_sonic"  # GR00T: the projector row a base is read with
    workers: int = 2
    traces: bool = True  # raw skin + events per rollout, for contact-dynamics plots
    trace_episodes: int | None = None  # with traces: only the first N rollouts per cell
    record_seed: int = 0  # first expert episode seed of the demonstrations
    dart_noise: float = 0.0  # DART noise std of the recording (0: the plain expert)
    # per-task DART noise where it differs from `dart_noise`: Table Sweeping's, Hugging's and
    # Cleanup's demonstrations need recovery labels (BENCHMARKS.md, "Why Sweeping fails at the
    # medium scale", "Hugging on recovery demonstrations", "Cleanup on DART demonstrations")
    task_dart: dict[str, float] = field(default_factory=dict)
    # skin deadband in counts after baseline removal (the paper's fixed 2); where the skin's noise
    # passes it (BENCHMARKS.md, "Sweeping: a press the skin does not feel") a larger one
    # is a probe of the benchmark, not the paper's recipe
    deadband: float = 2.0
    progress: bool = True
    timings: dict[str, float] = field(default_factory=dict)

    def steps_for(self, task: str) -> int:
        return self.task_steps.get(task, self.steps)

    def dart_for(self, task: str) -> float:
        return self.task_dart.get(task, self.dart_noise)

    @classmethod
    def quick(cls, tasks=("backtap",), variants=("no_tactile", "tactile_no_pred", "univlat"),
              seeds=(42,), episodes: int = 10, **kw: Any) -> ExperimentSettings:
        cells = tuple(Cell(t, v, s, episodes) for t in tasks for v in variants for s in seeds)
        return cls(cells=cells, **kw)

    @classmethod
    def medium(cls, tasks=ALL_TASKS, seeds=(42,), episodes: int = 10,
               spread_tasks: tuple[str, ...] = ("backtap", "basket", "hugging"),
               spread_seed: int = 43,
               **kw: Any) -> ExperimentSettings:
        """All five tasks x the four main variants at 10 rollouts, a second training seed on
        Back-Tap, Basket and Hugging (the spread: the contact tasks whose variants differ at
        this scale, where a seed moves a cell by up to 0.5; Sweeping's all score 0-1/10), and
        the three ablations on Sweeping and Back-Tap as in the paper:
        about nine hours on 2 CPU cores, resumable at every stage. Ordered so that an
        interrupted run has the main table first: main cells, then the spread, then the
        ablations. Back-Tap trains 3600 steps, Basket and Hugging 7200, Sweeping and Cleanup
        14 400 (`MEDIUM_STEPS`); Sweeping's, Hugging's and Cleanup's demonstrations are DART
        recordings (`PROFILE_DART`), Cleanup's with the overturn."""
        cells = [Cell(t, v, s, episodes) for t in tasks for v in MAIN_VARIANTS for s in seeds]
        cells += [Cell(t, v, spread_seed, episodes) for t in spread_tasks if t in tasks
                  for v in MAIN_VARIANTS if spread_seed not in seeds]
        cells += [Cell(t, v, s, episodes) for t in ("sweeping", "backtap") if t in tasks
                  for v in ABLATION_VARIANTS if v not in MAIN_VARIANTS for s in seeds]
        base = {"demos": 20, "steps": 7200, "task_steps": dict(MEDIUM_STEPS), "batch_size": 16,
                "task_dart": dict(PROFILE_DART)}
        return cls(cells=tuple(cells), **{**base, **kw})

    @classmethod
    def full(cls, tasks=ALL_TASKS, seeds=(42,), episodes: int = 20, ablation_episodes: int = 10,
             baseline: bool = True, **kw: Any) -> ExperimentSettings:
        cells = [Cell(t, v, s, episodes) for t in tasks for v in MAIN_VARIANTS for s in seeds]
        cells += [Cell(t, v, s, ablation_episodes) for t in ("sweeping", "backtap")
                  if t in tasks for v in ABLATION_VARIANTS if v != "univlat" for s in seeds]
        if baseline:
            cells += [Cell(t, "diffusion_policy", s, ablation_episodes) for t in tasks
                      for s in seeds]
        base = {"demos": 50, "steps": 10000, "batch_size": 32, "task_dart": dict(PROFILE_DART)}
        return cls(cells=tuple(cells), **{**base, **kw})


def record_or_reuse(data: Path, task: str, demos: int, workers: int, progress: bool,
                    seed: int = 0, dart_noise: float = 0.0) -> Path:
    from univlat.sim.record import RecordSettings, check_recording, record_dataset
    from univlat.sim.tasks import make_task

    if (data / "meta" / "info.json").exists():
        push = make_task(task).demonstration_task().dart_push_setting() if dart_noise else None
        check_recording(data, task, demos, seed, dart_noise, push)
    else:
        record_dataset(data, RecordSettings(task=task, episodes=demos, seed=seed,
                                            workers=workers, progress=progress,
                                            dart_noise=dart_noise))
    return data


def interim_every(steps: int) -> int:
    """Checkpoint period of an experiment's training run: six times per run, so an
    interrupted run resumes from at most a sixth of its steps back."""
    return max(1, -(-steps // 6))


def run_settings(run_dir: Path, steps: int, progress: bool) -> RunSettings:
    """Save every sixth of the run (the last one kept); resume when a checkpoint is there."""
    return RunSettings(out_dir=run_dir, log_every=50, save_every=interim_every(steps),
                       keep_last=1, progress=progress, tensorboard=False,
                       resume=latest_checkpoint(run_dir) is not None)


def check_run_deadband(run_dir: Path, deadband: float) -> None:
    """Refuse to reuse or resume a run whose checkpoints saw the skin through another deadband:
    its tactile pathway was trained on other features."""
    for norm in sorted(Path(run_dir).glob("checkpoint-*/normalization.json")):
        pre = json.loads(norm.read_text()).get("extras", {}).get("tactile_preprocessor") or {}
        if "deadband" in pre and float(pre["deadband"]) != float(deadband):
            raise ConfigError(f"{norm}: deadband {float(pre['deadband'])} counts, this run asks "
                              f"for {float(deadband)}; pass that deadband or another --out")


def train_or_reuse(cfg, inputs, run_dir: Path, progress: bool) -> Path:
    """Train `cfg` on inputs() = (episodes, normaliser) into run_dir; reuse its final
    checkpoint (then the inputs are never loaded); resume an interrupted run."""
    ckpt = run_dir / f"checkpoint-{cfg.optim.steps:07d}"
    if not ckpt.exists():
        episodes, normalizer = inputs()
        dataset = WindowDataset(episodes, history=cfg.tactile.history,
                                horizon=cfg.prediction.horizon, chunk=cfg.head.action_horizon,
                                normalizer=normalizer)
        train_policy(cfg, dataset, normalizer, run_settings(run_dir, cfg.optim.steps, progress))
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
    labels = [_base_label(base) for base in s.bases]  # a clear error before any work
    if len(set(labels)) < len(labels):
        raise ConfigError(f"--base: one checkpoint per backbone (got {labels}); rollouts are "
                          "recorded by backbone")
    results = ResultsLog(s.out_dir / "results.jsonl")
    done = results.done_keys()
    layout = jq_garment()
    start = time.time()
    eta = Eta([(c, b) for c in s.cells for b, _ in _runs_of(c, s)
               if any(_key(c, b, e) not in done for e in _episode_seeds(c))])
    log.info("experiment: %d of %d cells to run (the rest are in %s)", eta.total,
             sum(len(_runs_of(c, s)) for c in s.cells), results.path)
    timings = StageTimings(s.out_dir / "timings.json", s.timings)
    for task, group in itertools.groupby(s.cells, key=lambda c: c.task):  # in the cells' order
        todo = [c for c in group if _missing(c, s, done)]
        if not todo:
            log.info("%s: every rollout already in %s", task, results.path)
            continue
        t0 = time.time()
        recorded = (s.out_dir / "data" / task / "meta" / "info.json").exists()
        data = record_or_reuse(s.out_dir / "data" / task, task, s.demos, s.workers, s.progress,
                               s.record_seed, s.dart_for(task))
        if not recorded:
            timings.add(f"{task}/record", time.time() - t0)
        inputs: dict[str, tuple] = {}  # per backbone kind: episodes + normaliser
        for cell in todo:
            for backbone, base in _runs_of(cell, s):
                if not any(_key(cell, backbone, e) not in done for e in _episode_seeds(cell)):
                    continue
                run_dir = s.out_dir / "runs" / task / cell.variant / f"seed{cell.seed}"
                if base is not None:
                    run_dir = s.out_dir / "runs" / task / backbone / cell.variant / \
                        f"seed{cell.seed}"
                t0 = time.time()
                if base is None:
                    ckpt = _train_standin(cell, backbone, s, data, inputs, layout, run_dir)
                else:
                    ckpt = _train_on_base(cell, base, s, data, layout, run_dir)
                label = f"{task}/{backbone}/{cell.variant}/seed{cell.seed}"
                timings.add(f"{label}/train", time.time() - t0)
                eta.start(label)
                seeds = [e for e in _episode_seeds(cell) if _key(cell, backbone, e) not in done]
                t0 = time.time()
                evaluate(str(ckpt), s.out_dir / "eval" / run_dir.relative_to(s.out_dir / "runs"),
                         EvalSettings(task=task, seeds=tuple(seeds), workers=s.workers,
                                      progress=s.progress, traces=s.traces,
                                      trace_first=s.trace_episodes),
                         on_episode=lambda row, c=cell, k=backbone, p=ckpt: results.append(
                             rollout_record(c, k, p, row)))
                timings.add(f"{label}/eval", time.time() - t0)
                eta.finish(label)
    timings.add("total", time.time() - start)
    return results


class StageTimings:
    """Wall seconds of each stage, kept in `timings.json` beside the results so that a run
    resumed over several sessions still reports every stage's time; a resumed stage adds
    its seconds to the interrupted part's."""

    def __init__(self, path: Path, live: dict[str, float]) -> None:
        self.path, self.live = path, live
        if path.exists():
            live.update(json.loads(path.read_text()))

    def add(self, stage: str, seconds: float) -> None:
        self.live[stage] = round(self.live.get(stage, 0.0) + seconds, 1)
        tmp = self.path.with_suffix(".tmp")
        tmp.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(json.dumps(self.live, indent=1, sort_keys=True))
        tmp.replace(self.path)


class Eta:
    """One progress line per cell: what is done, what remains, and when it should end (the
    mean time of the cells run so far in this process times the cells left)."""

    def __init__(self, todo: list) -> None:
        self.total, self.done, self.t0 = len(todo), 0, time.time()

    def start(self, label: str) -> None:
        log.info("experiment: %s trained; rolling out (%d of %d cells left)", label,
                 self.total - self.done, self.total)

    def finish(self, label: str, now: float | None = None) -> str:
        self.done += 1
        now = time.time() if now is None else now
        left = self.total - self.done
        per = (now - self.t0) / self.done
        line = (f"experiment: {self.done}/{self.total} cells done ({label}); {left} left, "
                f"ETA {_clock(per * left)}" if left else
                f"experiment: all {self.total} cells done in {_clock(now - self.t0)}")
        log.info(line)
        return line


def _clock(seconds: float) -> str:
    m = round(seconds / 60)
    return f"{m // 60} h {m % 60:02d} min" if m >= 60 else f"{m} min"


def _runs_of(cell: Cell, s: ExperimentSettings) -> list[tuple[str, Path | None]]:
    """(backbone label, base checkpoint or None) pairs a cell is trained and rolled out as."""
    own = backbone_kind_for(cell.variant, "")
    if own or not s.bases:  # the from-scratch baseline, or no base: the stand-in
        return [(own or s.backbone, None)]
    return [(_base_label(base), base) for base in s.bases]


@functools.cache  # asked for every cell and rollout key: read each once
def _base_label(base: Path) -> str:
    from univlat.train.base import base_kind

    return BASE_LABELS[base_kind(base)]


BASE_LABELS = {"gr00t": "gr00t_n17", "pi05": "pi05"}


def _train_standin(cell: Cell, kind: str, s: ExperimentSettings, data: Path,
                   inputs: dict[str, tuple], layout, run_dir: Path) -> Path:
    cfg = make_config(s.preset, cell.variant, **{
        "backbone.kind": kind, "optim.steps": s.steps_for(cell.task),
        "optim.batch_size": s.batch_size, "optim.lr": 3e-4 if s.lr is None else s.lr,
        "optim.seed": cell.seed}, **task_chunk_overrides(cell.task),
        **layout_overrides(layout))

    def load() -> tuple:  # one encoding of the task's data per backbone kind
        if kind not in inputs:
            t0 = time.time()
            encoder = build_backbone(cfg.backbone, cfg.head.backbone_embedding_dim)
            inputs[kind] = lerobot_training_inputs([data], cfg, layout, encoder,
                                                   deadband=s.deadband,
                                                   cache_dir=s.out_dir / "cache",
                                                   progress=s.progress)
            key = f"{cell.task}/{kind}/load+encode"  # a resumed run adds, as every stage
            s.timings[key] = round(s.timings.get(key, 0.0) + time.time() - t0, 1)
        return inputs[kind]

    check_run_deadband(run_dir, s.deadband)
    return train_or_reuse(cfg, load, run_dir, s.progress)


def _train_on_base(cell: Cell, base: Path, s: ExperimentSettings, data: Path, layout,
                   run_dir: Path) -> Path:
    """Fine-tune `cell.variant` on `base` (the checkpoint's recipe, the experiment's scale)."""
    from univlat.train.base import prepare_base_run

    steps = s.steps_for(cell.task)
    ckpt = run_dir / f"checkpoint-{steps:07d}"
    check_run_deadband(run_dir, s.deadband)
    if ckpt.exists():
        return ckpt
    overrides: dict[str, Any] = {"optim.steps": steps, "optim.batch_size": s.batch_size,
                                 "optim.seed": cell.seed}
    if s.lr is not None:
        overrides["optim.lr"] = s.lr
    run = prepare_base_run(base, cell.variant, [data], layout, overrides=overrides,
                           embodiment=s.embodiment, deadband=s.deadband,
                           cache_dir=s.out_dir / "cache", progress=s.progress)
    train_policy(run.model.cfg, run.dataset, run.normalizer,
                 run_settings(run_dir, steps, s.progress), model=run.model)
    return ckpt


def _key(cell: Cell, backbone: str, episode: int) -> tuple:
    return rollout_key({"task": cell.task, "variant": cell.variant, "backbone": backbone,
                        "seed": cell.seed, "episode": episode})


def _episode_seeds(cell: Cell) -> list[int]:
    return [EVAL_SEED + i for i in range(cell.episodes)]


def _missing(cell: Cell, s: ExperimentSettings, done: set[tuple]) -> bool:
    return any(_key(cell, backbone, e) not in done
               for backbone, _ in _runs_of(cell, s) for e in _episode_seeds(cell))
