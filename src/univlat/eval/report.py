"""`univlat report RESULTS...`: the paper's evidence in one folder.

Writes `report.md` (success table with Avg. and Avg. w/o Back-Tap, the ablation table, the
Composed Cleanup stage score, the validity-check table, the dataset statistics) and figures:
`success.png`, `cross_backbone.png` (when results span backbones), `contact_<task>.png` (the
response y(t) of one rollout per variant on the skin the task presses, aligned with the task's
events, for tasks that log events or when traces exist) and `bodymap_<task>_<variant>.png`.
A cell whose rows name traces that are not on this machine keeps the figures already in the
folder (its body map, its task's contact figure), and the report names it.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from univlat.eval.results import read_results
from univlat.eval.tables import (
    ABLATION_VARIANTS,
    MAIN_VARIANTS,
    TASK_TITLES,
    VARIANT_TITLES,
    ablation_table,
    group,
    seed_table,
    stage_table,
    success_table,
    validity_table,
)

log = logging.getLogger(__name__)


def _write(path: Path, text: str) -> Path:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
    return path


def _first_traces(records: list[dict[str, Any]]) -> dict[tuple[str, str], Path]:
    """Per (task, variant), the lowest-episode rollout with a trace file in which the skin was
    pressed (the lowest-episode one if none was): a figure of an untouched skin says nothing."""
    from univlat.data.rollout_trace import read_rollout, was_touched

    out: dict[tuple[str, str], Path] = {}
    for (task, variant), rows in group(records, "task", "variant").items():
        with_trace = sorted((r for r in rows if r.get("trace") and Path(r["trace"]).is_file()),
                            key=lambda r: r["episode"])
        if not with_trace:
            continue
        paths = [Path(r["trace"]) for r in with_trace]
        out[(task, variant)] = next((p for p in paths if was_touched(read_rollout(p))), paths[0])
    return out


def _cells_without_traces(records: list[dict[str, Any]],
                          traces: dict[tuple[str, str], Path]) -> list[tuple[str, str]]:
    """(task, variant) cells whose rows name traces, none of which is on this machine (the
    results were copied without the run folder)."""
    named = dict.fromkeys((r["task"], r["variant"]) for r in records if r.get("trace"))
    return [cell for cell in named if cell not in traces]


def contact_figures(traces: dict[tuple[str, str], Path], out: Path,
                    tasks: Sequence[str] | None = None) -> list[Path]:
    """y(t) of one rollout per variant (`_first_traces`) for each task (or those in `tasks`),
    on the task's contact device (the paper's figure for Basket Loading, aligned to the
    handover; Back-Tap's torso with its presses and releases marked)."""
    from univlat.eval.contact import contact_device, plot_contact_dynamics, trace_from_rollout

    figures = []
    for task in dict.fromkeys(t for t, _ in traces):
        if tasks is not None and task not in tasks:
            continue
        curves = []
        for (t, variant), path in traces.items():
            if t == task:
                trace = trace_from_rollout(path, device=contact_device(task))
                trace.label = VARIANT_TITLES.get(variant, variant)
                curves.append(trace)
        align = "handover" if any(name == "handover" for c in curves for _, name in c.events) \
            else None
        figures.append(plot_contact_dynamics(
            curves, out / f"contact_{task}.png",
            title=f"{TASK_TITLES.get(task, task)} contact dynamics "
                  f"({contact_device(task).replace('_', ' ')})", align_to=align))
    return figures


def body_maps(records: list[dict[str, Any]], traces: dict[tuple[str, str], Path],
              out: Path) -> list[Path]:
    from univlat.data.rollout_trace import read_rollout
    from univlat.eval.bodymap import body_map_strip
    from univlat.tactile.layout import jq_garment

    maps = []
    episodes = {(r["task"], r["variant"], r.get("trace")): r["episode"] for r in records}
    for (task, variant), path in traces.items():
        rec = read_rollout(path)
        title = (f"{TASK_TITLES.get(task, task)}: {VARIANT_TITLES.get(variant, variant)}, "
                 f"episode {episodes.get((task, variant, str(path)), '?')}")
        maps.append(body_map_strip(rec.frames, rec.time, jq_garment(),
                                   out / f"bodymap_{task}_{variant}.png", every_s=2.0,
                                   events=rec.events, title=title))
    return maps


def write_report(results: Sequence[str | Path], out_dir: str | Path,
                 datasets: Sequence[str | Path] = (), figures: bool = True) -> Path:
    records = read_results(results)
    if not records:
        raise ValueError(f"{', '.join(map(str, results))}: no rollouts to report")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    variants = {r["variant"] for r in records}
    backbones = sorted({r.get("backbone", "embedded") for r in records})
    parts = ["# Uni-VLaT results", "",
             f"{len(records)} closed-loop rollouts from {', '.join(map(str, results))}. Every "
             "rate: successes / rollouts and the 95 % Wilson interval in brackets. Avg.: the "
             "mean of per-task rates; its interval is Wilson's on the pooled rollouts.", ""]
    main = [v for v in (*MAIN_VARIANTS, "diffusion_policy") if v in variants]
    per_variant = {v: {r.get("backbone", "embedded") for r in records if r["variant"] == v}
                   for v in main}
    if main and all(len(b) == 1 for b in per_variant.values()):
        parts += ["## Success rates", "", success_table(records, main), ""]
    else:  # a cross-backbone comparison: one table per backbone
        for b in backbones:
            recs = [r for r in records if r.get("backbone", "embedded") == b]
            cols = [v for v in main if any(r["variant"] == v for r in recs)]
            if cols:
                parts += [f"## Success rates ({b} backbone)", "", success_table(recs, cols),
                          ""]
    spread = seed_table(records)
    if spread:
        parts += ["## Training-seed spread", "",
                  "The tables above pool a cell's training seeds; here each seed apart, and "
                  "the spread between its best and worst seed.", "", spread, ""]
    if variants & (set(ABLATION_VARIANTS) - {"univlat"}):
        parts += ["## Ablations", "", ablation_table(records), ""]
    stages = stage_table(records)
    if stages:
        parts += ["## Composed Cleanup stage score", "",
                  "S_stage = 100 / N * sum_i (1/3) sum_j c_ij over the three scored stages.",
                  "", stages, ""]
    validity = validity_table(records)
    if validity:
        parts += ["## Deployment validity check", "",
                  "Chunks rejected before execution (shape, finiteness, max |token| <= 1.25), "
                  "as the paper screens its from-scratch Diffusion Policy.", "", validity, ""]
    if datasets:
        from univlat.data.report import dataset_table

        parts += ["## Demonstrations", "", dataset_table(list(datasets), TASK_TITLES), ""]
    if figures:
        from univlat.eval.figures import cross_backbone_bars, success_bars

        made = [success_bars(records, out / "success.png")]
        if len(backbones) > 1:
            made.append(cross_backbone_bars(records, out / "cross_backbone.png"))
        traces = _first_traces(records)  # reads the traces: once for both kinds of figure
        missing = _cells_without_traces(records, traces)
        # a task with a cell's traces missing keeps an earlier drawing of its contact figure
        # rather than one redrawn without that cell
        kept = [p for p in dict.fromkeys(out / f"contact_{t}.png" for t, _ in missing)
                if p.is_file()]
        redraw = [t for t, _ in traces if out / f"contact_{t}.png" not in kept]
        made += contact_figures(traces, out, tasks=redraw)
        made += body_maps(records, traces, out)
        kept += [p for p in (out / f"bodymap_{t}_{v}.png" for t, v in missing) if p.is_file()]
        # contact figures before body maps, drawn or kept
        shown = made[:1] + sorted(made[1:] + kept, key=lambda p: not p.name.startswith(
            ("contact_", "cross_backbone")))
        parts += ["## Figures", ""] + [f"![{p.stem}]({p.name})" for p in shown] + [""]
        if missing:
            cells = ", ".join(f"{TASK_TITLES.get(t, t)} / {VARIANT_TITLES.get(v, v)}"
                              for t, v in missing)
            parts += [f"The skin traces of {len(missing)} cell{'s' * (len(missing) != 1)} "
                      "are not on this machine "
                      f"({cells}). "
                      + (f"{len(kept)} figures that need them are kept from an earlier "
                         "drawing: " + ", ".join(p.name for p in kept) + ". "
                         if kept else "")
                      + "Rerun those cells' rollouts with traces to redraw them.", ""]
        if not traces and not missing:
            parts += ["No rollout in these results kept its skin trace (they were run with "
                      "`--no-traces`, or by an older `univlat bench`), so there are no "
                      "contact-dynamics plots or body maps; rerun the rollouts with traces to "
                      "get them.", ""]
    path = _write(out / "report.md", "\n".join(parts))
    log.info("report: %s (%d rollouts)", path, len(records))
    return path
