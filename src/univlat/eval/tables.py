"""The paper's tables from rollout records, each rate with its count and 95 % Wilson interval.

- `success_table`: task x variant, then Avg. and Avg. w/o Back-Tap (the mean of per-task rates,
  as the paper averages; the interval is Wilson's around that mean at the tasks' effective
  count, `stats.mean_rate_interval`, the pooled rollouts' when every task has as many);
- `ablation_table`: variant x (Sweeping, Back-Tap, Avg.), Full Uni-VLaT on the ablations'
  training seeds only, so that every row compares the same draws;
- `seed_table`: each task x variant trained on more than one seed, per seed and pooled (the
  other tables pool a cell's seeds; this one shows their spread);
- `stage_table`: Composed Cleanup's S_stage per variant, with each stage's completion rate;
- `validity_table`: success next to the share of predicted chunks that failed the deployment
  validity check (how the paper reports its from-scratch Diffusion Policy).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable
from typing import Any

from univlat.eval.stats import format_rate, mean_rate_interval, stage_score

TASK_ORDER = ("backtap", "sweeping", "basket", "hugging", "cleanup")
TASK_TITLES = {"backtap": "Back-Tap Walking", "sweeping": "Table Sweeping",
               "basket": "Basket Loading", "hugging": "Human-Robot Hugging",
               "cleanup": "Composed Cleanup"}
VARIANT_ORDER = ("no_tactile", "tactile_no_pred", "tactile_pred", "univlat",
                 "multimodal_input_pred", "pre_dit_tactile_pred", "delta_targets",
                 "diffusion_policy")
VARIANT_TITLES = {"no_tactile": "No Tactile", "tactile_no_pred": "Tactile w/o Pred.",
                  "tactile_pred": "Tactile Prediction", "univlat": "Uni-VLaT",
                  "multimodal_input_pred": "Multimodal-Input Prediction",
                  "pre_dit_tactile_pred": "Pre-DiT Tactile Prediction",
                  "delta_targets": "Delta Prediction Targets",
                  "diffusion_policy": "Diffusion Policy (scratch)"}
MAIN_VARIANTS = ("no_tactile", "tactile_no_pred", "tactile_pred", "univlat")
ABLATION_VARIANTS = ("univlat", "multimodal_input_pred", "pre_dit_tactile_pred",
                     "delta_targets")


def _ordered(values: Iterable[str], order: tuple[str, ...]) -> list[str]:
    vals = set(values)
    return [v for v in order if v in vals] + sorted(vals - set(order))


def group(records: Iterable[dict[str, Any]], *fields: str) -> dict[tuple, list[dict]]:
    out: dict[tuple, list[dict]] = defaultdict(list)
    for r in records:
        out[tuple(r.get(f, "embedded" if f == "backbone" else None) for f in fields)].append(r)
    return out


def counts(rows: list[dict]) -> tuple[int, int]:
    return sum(bool(r["success"]) for r in rows), len(rows)


def _average_cell(cells: list[tuple[int, int]]) -> str:
    cells = [c for c in cells if c[1] > 0]
    if not cells:
        return "-"
    mean, lo, hi = mean_rate_interval(cells)
    n = sum(c[1] for c in cells)
    return f"{100 * mean:.1f} % (N={n}) [{100 * lo:.0f}-{100 * hi:.0f}]"


def success_table(records: list[dict[str, Any]], variants: Iterable[str] | None = None,
                  backbone: str | None = None) -> str:
    recs = [r for r in records if backbone is None or r.get("backbone", "embedded") == backbone]
    by = group(recs, "task", "variant")
    tasks = _ordered({t for t, _ in by}, TASK_ORDER)
    variants = list(variants) if variants is not None else _ordered({v for _, v in by},
                                                                    VARIANT_ORDER)
    lines = ["| Task | " + " | ".join(VARIANT_TITLES.get(v, v) for v in variants) + " |",
             "|---|" + "---:|" * len(variants)]
    for t in tasks:
        cells = [format_rate(*counts(by[(t, v)])) if (t, v) in by else "-" for v in variants]
        lines.append(f"| {TASK_TITLES.get(t, t)} | " + " | ".join(cells) + " |")
    if len(tasks) > 1:
        for title, subset in (("**Avg.**", tasks),
                              ("**Avg. w/o Back-Tap**", [t for t in tasks if t != "backtap"])):
            if not subset or (title.startswith("**Avg. w/o") and len(subset) == len(tasks)):
                continue
            row = [_average_cell([counts(by[(t, v)]) for t in subset if (t, v) in by])
                   for v in variants]
            lines.append(f"| {title} | " + " | ".join(row) + " |")
    return "\n".join(lines)


def ablation_table(records: list[dict[str, Any]], tasks: tuple[str, ...] = ("sweeping",
                                                                           "backtap")) -> str:
    seeds = {r["seed"] for r in records if r["variant"] in ABLATION_VARIANTS
             and r["variant"] != "univlat" and r["task"] in tasks}
    by = group([r for r in records if not seeds or r["seed"] in seeds], "task", "variant")
    variants = [v for v in ABLATION_VARIANTS if any((t, v) in by for t in tasks)]
    heads = [TASK_TITLES.get(t, t).split()[-1] if t == "sweeping" else "Back-Tap"
             for t in tasks]
    lines = ["| Variant | " + " | ".join(heads) + " | Avg. |", "|---|" + "---:|" * (len(tasks)
                                                                              + 1)]
    for v in variants:
        cells = [format_rate(*counts(by[(t, v)])) if (t, v) in by else "-" for t in tasks]
        avg = _average_cell([counts(by[(t, v)]) for t in tasks if (t, v) in by])
        name = "**Full Uni-VLaT**" if v == "univlat" else VARIANT_TITLES.get(v, v)
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {avg} |")
    return "\n".join(lines)


def seed_table(records: list[dict[str, Any]]) -> str:
    """Rows: the task x variant cells trained on two or more seeds; columns: each training
    seed's rate, the pooled rate, and the spread (highest minus lowest seed's rate)."""
    by = group(records, "task", "variant", "seed")
    cells: dict[tuple[str, str], dict[int, list[dict]]] = defaultdict(dict)
    for (t, v, s), rows in by.items():
        cells[(t, v)][s] = rows
    multi = {k: per_seed for k, per_seed in cells.items() if len(per_seed) > 1}
    if not multi:
        return ""
    seeds = sorted({s for per_seed in multi.values() for s in per_seed})
    lines = ["| Task | Variant | " + " | ".join(f"seed {s}" for s in seeds)
             + " | pooled | spread |", "|---|---|" + "---:|" * (len(seeds) + 2)]
    order = {t: i for i, t in enumerate(TASK_ORDER)}
    for t, v in sorted(multi, key=lambda k: (order.get(k[0], 99), VARIANT_ORDER.index(k[1])
                                             if k[1] in VARIANT_ORDER else 99, k[1])):
        per_seed = {s: counts(rows) for s, rows in multi[(t, v)].items()}  # (k, n) per seed
        share = [k / n for k, n in per_seed.values()]
        cols = [f"{per_seed[s][0]}/{per_seed[s][1]}" if s in per_seed else "-" for s in seeds]
        pooled = tuple(map(sum, zip(*per_seed.values(), strict=True)))
        lines.append(f"| {TASK_TITLES.get(t, t)} | {VARIANT_TITLES.get(v, v)} | "
                     + " | ".join(cols) + f" | {format_rate(*pooled)} | "
                     f"{100 * (max(share) - min(share)):.0f} pts |")
    return "\n".join(lines)


def stage_table(records: list[dict[str, Any]], task: str = "cleanup") -> str:
    by = group([r for r in records if r["task"] == task and r.get("stages")], "variant")
    if not by:
        return ""
    names = tuple(next(iter(by.values()))[0]["stages"])
    lines = ["| Variant | S_stage | " + " | ".join(names) + " | end-to-end |",
             "|---|---:|" + "---:|" * (len(names) + 1)]
    for v in _ordered([k[0] for k in by], VARIANT_ORDER):
        rows = by[(v,)]
        score = stage_score([r["stages"] for r in rows], names)
        per_stage = [format_rate(sum(bool(r["stages"][n]) for r in rows), len(rows))
                     for n in names]
        lines.append(f"| {VARIANT_TITLES.get(v, v)} | {score:.1f} | " + " | ".join(per_stage)
                     + f" | {format_rate(*counts(rows))} |")
    return "\n".join(lines)


def validity_table(records: list[dict[str, Any]]) -> str:
    """Per task x variant: success and chunks rejected by the validity check."""
    by = group([r for r in records if "chunks" in r], "task", "variant", "backbone")
    if not by:
        return ""
    lines = ["| Task | Variant | Backbone | Success | Chunks rejected |", "|---|---|---|---:|---:|"]
    for (t, v, b) in sorted(by, key=lambda k: (TASK_ORDER.index(k[0]) if k[0] in TASK_ORDER
                                               else 99, k[1], k[2])):
        rows = by[(t, v, b)]
        chunks = sum(int(r.get("chunks", 0)) for r in rows)
        rejected = sum(int(r.get("chunks_rejected", 0)) for r in rows)
        share = f"{rejected}/{chunks} ({100 * rejected / chunks:.1f} %)" if chunks else "-"
        lines.append(f"| {TASK_TITLES.get(t, t)} | {VARIANT_TITLES.get(v, v)} | {b} | "
                     f"{format_rate(*counts(rows))} | {share} |")
    return "\n".join(lines)
