"""`univlat bench`: the quick benchmark, the README's main job, on the experiment runner.

Quick (~10-15 min on 2 CPU cores): Back-Tap Walking, no_tactile / tactile_no_pred / univlat on
the embedded default backbone, 12 demonstrations, 3600 steps, 10 closed-loop rollouts each.
`full`: all five tasks and the paper's four main variants at a larger scale (hours on a CPU).

It is `univlat experiment` with these cells: everything lands in `out_dir` (datasets under
`data/<task>`, runs, evaluation logs, `results.jsonl`), resumes the same way, and writes
`results.md` / `results.json` with the paper-style table (each rate with its 95 % interval).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from univlat.eval.experiment import ALL_TASKS, ExperimentSettings, run_experiment
from univlat.eval.tables import MAIN_VARIANTS, success_table

QUICK_VARIANTS = ("no_tactile", "tactile_no_pred", "univlat")
FULL_VARIANTS = MAIN_VARIANTS


@dataclass
class BenchmarkSettings:
    out_dir: Path = Path("runs/bench")
    tasks: tuple[str, ...] = ("backtap",)
    variants: tuple[str, ...] = QUICK_VARIANTS
    demos: int = 12
    eval_episodes: int = 10
    steps: int = 3600  # univlat: 0/10 at 1200 and 0-8/10 at 2400 (by recording), 10/10 here
    batch_size: int = 16
    lr: float = 3e-4
    preset: str = "tiny"
    backbone: str = "embedded"
    workers: int = 2
    seed: int = 42
    progress: bool = True
    # rollouts per variant that keep their skin trace, for the report's contact-dynamics plot
    # and body maps (a trace is ~1 MB)
    trace_episodes: int = 2
    record_seed: int = 0  # the demonstrations' first expert seed (the verdict's spread over it
    # is in the README)
    timings: dict[str, float] = field(default_factory=dict)

    @classmethod
    def full(cls, **kw: Any) -> BenchmarkSettings:
        base = {"tasks": ALL_TASKS, "variants": FULL_VARIANTS, "demos": 50,
                "eval_episodes": 20, "steps": 10000, "batch_size": 32}
        return cls(**{**base, **kw})


def run_benchmark(s: BenchmarkSettings) -> list[dict[str, Any]]:
    """Run (or resume) the benchmark; returns its rollout records."""
    exp = ExperimentSettings.quick(
        tasks=s.tasks, variants=s.variants, seeds=(s.seed,), episodes=s.eval_episodes,
        out_dir=s.out_dir, demos=s.demos, steps=s.steps, batch_size=s.batch_size, lr=s.lr,
        preset=s.preset, backbone=s.backbone, workers=s.workers, progress=s.progress,
        traces=True, trace_episodes=s.trace_episodes, record_seed=s.record_seed)
    records = [r for r in run_experiment(exp).read()
               if r["task"] in s.tasks and r["variant"] in s.variants and r["seed"] == s.seed]
    s.timings.update(exp.timings)
    settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(s).items()}
    (s.out_dir / "results.json").write_text(json.dumps({"settings": settings,
                                                        "rollouts": records}, indent=2))
    (s.out_dir / "results.md").write_text(format_success_table(records, s.variants) + "\n")
    return records


def format_success_table(records: list[dict[str, Any]],
                         variants: tuple[str, ...] | None = None) -> str:
    return success_table(records, variants)
