"""Success rates with the uncertainty the paper leaves out: Wilson score intervals.

With 10-20 rollouts per cell a rate of 80 % is compatible with anything from about 50 to 95 %;
the Wilson interval stays inside [0, 1] and behaves at 0 and n successes, unlike the normal
approximation.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping

Z95 = 1.959963984540054  # two-sided 95 %


def wilson_interval(successes: float, n: float, z: float = Z95) -> tuple[float, float]:
    """(low, high) of the Wilson score interval for `successes` of `n` trials (an effective,
    non-integer count works alike)."""
    if n < 0 or not 0 <= successes <= max(n, 0):
        raise ValueError(f"wilson_interval: expected 0 <= successes <= n, got {successes} of {n}")
    if n == 0:
        return 0.0, 1.0  # no information
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def mean_rate_interval(cells: Iterable[tuple[int, int]], z: float = Z95
                       ) -> tuple[float, float, float]:
    """(mean, low, high): the equal-weight mean of per-cell rates (the paper averages its tasks
    so) and a Wilson interval around it, at the effective count K^2 / sum_i 1/n_i of K cells
    (the variance of the mean when the cells' rates are alike). With equal n_i that count is
    the pooled one and the interval is the pooled rollouts'; with unequal n_i the pooled
    interval is centred on the pooled rate, not on the mean it is printed beside."""
    cells = [(k, n) for k, n in cells if n > 0]
    if not cells:
        raise ValueError("mean_rate_interval: no cell with rollouts")
    for k, n in cells:
        if not 0 <= k <= n:
            raise ValueError(f"mean_rate_interval: expected 0 <= successes <= n, got {k} of {n}")
    mean = sum(k / n for k, n in cells) / len(cells)
    n_eff = len(cells) ** 2 / sum(1 / n for _, n in cells)
    lo, hi = wilson_interval(mean * n_eff, n_eff, z)
    return mean, lo, hi


def format_rate(successes: int, n: int) -> str:
    """'80 % (8/10) [49-94]': rate, counts and the 95 % Wilson interval in percent."""
    if n == 0:
        return "- (0 rollouts)"
    lo, hi = wilson_interval(successes, n)
    return f"{100 * successes / n:.0f} % ({successes}/{n}) [{100 * lo:.0f}-{100 * hi:.0f}]"


def stage_score(stages: Iterable[Mapping[str, bool]], names: tuple[str, ...] | None = None
                ) -> float:
    """The paper's S_stage = 100 / N * sum_i (1 / J) sum_j c_ij over N rollouts and the J
    scored stages (three for Composed Cleanup); every rollout must score the same stages."""
    rows = list(stages)
    if not rows:
        raise ValueError("stage_score: no rollouts")
    names = tuple(names or rows[0])
    if not names:
        raise ValueError("stage_score: rollouts carry no stage flags")
    total = 0.0
    for i, row in enumerate(rows):
        if set(row) != set(names):
            raise ValueError(f"stage_score: rollout {i} scores stages {sorted(row)}, expected "
                             f"{sorted(names)}")
        total += sum(bool(row[n]) for n in names) / len(names)
    return 100.0 * total / len(rows)
