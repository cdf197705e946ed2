"""The quick benchmark: demonstrations -> train variants -> closed-loop success table.

Quick (the README's main job, ~10-15 min on 2 CPU cores): Back-Tap Walking, no_tactile /
tactile_no_pred / univlat on the embedded default backbone. `full`: all five tasks and the
paper's four main variants at a larger scale (hours on a CPU; a GPU shortens training).

Everything lands in `out_dir`: the recorded datasets (`data/<task>`), one run directory per
(task, variant) with its checkpoint, the evaluation logs and image strips, and `results.md` /
`results.json` with the paper-style table.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from univlat.config import backbone_kind_for, make_config
from univlat.data.windows import WindowDataset
from univlat.model.backbone import build_backbone
from univlat.sim.evaluate import EvalSettings, evaluate
from univlat.sim.record import RecordSettings, record_dataset
from univlat.tactile.layout import jq_garment
from univlat.train.inputs import layout_overrides, lerobot_training_inputs
from univlat.train.trainer import RunSettings, train_policy

log = logging.getLogger(__name__)
QUICK_VARIANTS = ("no_tactile", "tactile_no_pred", "univlat")
FULL_VARIANTS = ("no_tactile", "tactile_no_pred", "tactile_pred", "univlat")
ALL_TASKS = ("backtap", "sweeping", "basket", "hugging", "cleanup")
TASK_TITLES = {"backtap": "Back-Tap Walking", "sweeping": "Table Sweeping",
               "basket": "Basket Loading", "hugging": "Human-Robot Hugging",
               "cleanup": "Composed Cleanup"}
VARIANT_TITLES = {"no_tactile": "No Tactile", "tactile_no_pred": "Tactile w/o Pred",
                  "tactile_pred": "Tactile Pred", "univlat": "Uni-VLaT",
                  "diffusion_policy": "Diffusion Policy"}


@dataclass
class BenchmarkSettings:
    out_dir: Path = Path("runs/bench")
    tasks: tuple[str, ...] = ("backtap",)
    variants: tuple[str, ...] = QUICK_VARIANTS
    demos: int = 12
    eval_episodes: int = 10
    steps: int = 2400  # at 1200, univlat still walked off unprompted in ~3 % of chunks
    batch_size: int = 16
    lr: float = 3e-4
    preset: str = "tiny"
    backbone: str = "embedded"
    workers: int = 2
    seed: int = 42
    progress: bool = True
    timings: dict[str, float] = field(default_factory=dict)

    @classmethod
    def full(cls, **kw) -> BenchmarkSettings:
        base = {"tasks": ALL_TASKS, "variants": FULL_VARIANTS, "demos": 50,
                "eval_episodes": 20, "steps": 10000, "batch_size": 32}
        return cls(**{**base, **kw})


def _timed(s: BenchmarkSettings, key: str, t0: float) -> None:
    s.timings[key] = round(time.time() - t0, 1)


def run_benchmark(s: BenchmarkSettings) -> list[dict]:
    layout = jq_garment()
    rows = []
    start = time.time()
    for task in s.tasks:
        data = s.out_dir / "data" / task
        t0 = time.time()
        if (data / "meta" / "info.json").exists():
            check_recording(data, task, s.demos)
        else:
            record_dataset(data, RecordSettings(task=task, episodes=s.demos, seed=0,
                                                workers=s.workers, progress=s.progress))
        _timed(s, f"{task}/record", t0)
        inputs: dict[str, tuple] = {}  # per backbone kind: episodes + normaliser
        for variant in s.variants:
            kind = backbone_kind_for(variant, s.backbone)  # the baseline brings its own
            cfg = make_config(s.preset, variant, **{
                "backbone.kind": kind, "optim.steps": s.steps,
                "optim.batch_size": s.batch_size, "optim.lr": s.lr, "optim.seed": s.seed},
                **layout_overrides(layout))
            if kind not in inputs:
                encoder = build_backbone(cfg.backbone, cfg.head.backbone_embedding_dim)
                t0 = time.time()
                inputs[kind] = lerobot_training_inputs([data], cfg, layout, encoder,
                                                       cache_dir=s.out_dir / "cache",
                                                       progress=s.progress)
                _timed(s, f"{task}/load+encode" + ("" if kind == s.backbone else f"/{kind}"), t0)
            episodes, normalizer = inputs[kind]
            dataset = WindowDataset(episodes, history=cfg.tactile.history,
                                    horizon=cfg.prediction.horizon,
                                    chunk=cfg.head.action_horizon, normalizer=normalizer)
            run_dir = s.out_dir / "runs" / task / variant
            ckpt = run_dir / f"checkpoint-{s.steps:07d}"
            t0 = time.time()
            if not ckpt.exists():
                train_policy(cfg, dataset, normalizer,
                             RunSettings(out_dir=run_dir, log_every=50, save_every=s.steps,
                                         keep_last=1, progress=s.progress, tensorboard=False))
            _timed(s, f"{task}/{variant}/train", t0)
            t0 = time.time()
            summary = evaluate(str(ckpt), s.out_dir / "eval" / task / variant,
                               EvalSettings(task=task, episodes=s.eval_episodes,
                                            workers=s.workers, progress=s.progress))
            _timed(s, f"{task}/{variant}/eval", t0)
            rows.append({"task": task, "variant": variant, **summary})
            log.info("%s / %s: success %.0f %%", task, variant, 100 * summary["success_rate"])
    s.timings["total"] = round(time.time() - start, 1)
    s.out_dir.mkdir(parents=True, exist_ok=True)
    settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(s).items()}
    (s.out_dir / "results.json").write_text(json.dumps({"settings": settings, "rows": rows},
                                                       indent=2))
    (s.out_dir / "results.md").write_text(format_success_table(rows) + "\n")
    return rows


def check_recording(data: Path, task: str, demos: int) -> None:
    """A dataset left by an earlier run is reused only if it holds what this run asks for."""
    meta = data / "meta" / "sim_recording.json"
    if not meta.exists():
        raise ValueError(f"{data}: exists but was not recorded by `univlat sim record` "
                         f"(no {meta.name}); use another --out")
    rec = json.loads(meta.read_text())
    if rec.get("task") != task or rec.get("kept") != demos:
        raise ValueError(f"{data}: holds {rec.get('kept')} demonstrations of "
                         f"{rec.get('task')!r}, this run asks for {demos} of {task!r}; use "
                         f"another --out or the same --demos")


def format_success_table(rows: list[dict]) -> str:
    """Tasks x variants, success rate (successes / episodes); Cleanup adds its stage score."""
    variants = list(dict.fromkeys(r["variant"] for r in rows))
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    by = {(r["task"], r["variant"]): r for r in rows}
    head = "| Task | " + " | ".join(VARIANT_TITLES.get(v, v) for v in variants) + " |"
    lines = [head, "|---|" + "---:|" * len(variants)]
    for task in tasks:
        cells = []
        for v in variants:
            r = by.get((task, v))
            if r is None:
                cells.append("-")
                continue
            cell = f"{100 * r['success_rate']:.0f} % ({r['successes']}/{r['episodes']})"
            if task == "cleanup":
                cell += f", stage {r['stage_score']:.1f}"
            cells.append(cell)
        lines.append(f"| {TASK_TITLES.get(task, task)} | " + " | ".join(cells) + " |")
    if len(tasks) > 1:
        avg = []
        for v in variants:
            rates = [by[(t, v)]["success_rate"] for t in tasks if (t, v) in by]
            avg.append(f"{100 * sum(rates) / len(rates):.1f} %")
        lines.append("| **Average** | " + " | ".join(avg) + " |")
    return "\n".join(lines)
