"""Bar figures of success rates with 95 % Wilson intervals (matplotlib, Agg, written atomically).

`success_bars`: tasks on the x axis, one bar per variant. `cross_backbone_bars`: the paper's
cross-policy figure: success per task for each (backbone, variant) pair, and Composed Cleanup's
stage score on the right.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from univlat.eval.stats import stage_score, wilson_interval
from univlat.eval.tables import (
    TASK_ORDER,
    TASK_TITLES,
    VARIANT_ORDER,
    VARIANT_TITLES,
    counts,
    group,
)


def _plt():
    try:
        import matplotlib
    except ImportError as err:
        raise ImportError("figures need matplotlib: pip install -e '.[eval]'") from err
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=120, bbox_inches="tight")
    os.replace(tmp, path)
    return path


def _bars(ax, groups: list[str], series: list[tuple[str, list[tuple[int, int] | None]]]) -> None:
    width = 0.8 / max(len(series), 1)
    x = np.arange(len(groups))
    for i, (label, cells) in enumerate(series):
        rates, lo, hi = [], [], []
        for c in cells:
            if c is None or c[1] == 0:
                rates.append(np.nan)
                lo.append(0.0)
                hi.append(0.0)
                continue
            r = c[0] / c[1]
            low, high = wilson_interval(*c)
            rates.append(100 * r)
            lo.append(max(0.0, 100 * (r - low)))  # float rounding at 0 or n successes
            hi.append(max(0.0, 100 * (high - r)))
        ax.bar(x + (i - (len(series) - 1) / 2) * width, rates, width, yerr=[lo, hi],
               capsize=3, label=label)
    ax.set_xticks(x, groups, rotation=15)
    ax.set_ylim(0, 105)
    ax.set_ylabel("success rate (%), 95 % Wilson")
    ax.grid(axis="y", alpha=0.3)


def success_bars(records: list[dict[str, Any]], path: str | Path) -> Path:
    plt = _plt()
    by = group(records, "task", "variant")
    tasks = [t for t in TASK_ORDER if any(k[0] == t for k in by)]
    variants = [v for v in VARIANT_ORDER if any(k[1] == v for k in by)]
    series = [(VARIANT_TITLES.get(v, v), [counts(by[(t, v)]) if (t, v) in by else None
                                          for t in tasks]) for v in variants]
    fig, ax = plt.subplots(figsize=(2.2 + 1.6 * len(tasks), 3.6))
    _bars(ax, [TASK_TITLES.get(t, t) for t in tasks], series)
    n = sorted({c[1] for _, cells in series for c in cells if c})
    ax.set_title(f"closed-loop success (rollouts per bar: {', '.join(map(str, n))})")
    ax.legend(fontsize=8, ncol=2)
    fig.tight_layout()
    out = save_figure(fig, path)
    plt.close(fig)
    return out


def cross_backbone_bars(records: list[dict[str, Any]], path: str | Path) -> Path:
    plt = _plt()
    by = group(records, "task", "backbone", "variant")
    tasks = [t for t in TASK_ORDER if t != "cleanup" and any(k[0] == t for k in by)]
    pairs = sorted({(b, v) for _, b, v in by},
                   key=lambda p: (p[0], VARIANT_ORDER.index(p[1]) if p[1] in VARIANT_ORDER
                                  else 99))
    series = [(f"{b}: {VARIANT_TITLES.get(v, v)}",
               [counts(by[(t, b, v)]) if (t, b, v) in by else None for t in tasks])
              for b, v in pairs]
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(max(8.0, 4 + 1.7 * len(tasks)), 4.2),
                                  gridspec_kw={"width_ratios": [max(len(tasks), 1.5), 1.2]})
    _bars(ax, [TASK_TITLES.get(t, t) for t in tasks], series)
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.18), ncol=2)
    ax.set_title("success per task")
    scores = []
    for b, v in pairs:
        rows = [r for r in by.get(("cleanup", b, v), []) if r.get("stages")]
        scores.append(stage_score([r["stages"] for r in rows]) if rows else np.nan)
    ax2.bar(np.arange(len(pairs)), scores, color=[f"C{i}" for i in range(len(pairs))])
    ax2.set_xticks(np.arange(len(pairs)), [f"{b}\n{v}" for b, v in pairs], fontsize=6,
                   rotation=30)
    ax2.set_ylim(0, 105)
    if np.isnan(scores).all():
        ax2.text(0.5, 0.5, "no Composed Cleanup rollouts", ha="center", va="center",
                 transform=ax2.transAxes, fontsize=8, color="0.4")
    ax2.set_title("Composed Cleanup S_stage")
    fig.tight_layout()
    out = save_figure(fig, path)
    plt.close(fig)
    return out
