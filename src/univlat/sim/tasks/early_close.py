"""A close begun before the touch, for DART recordings (`Task.dart_push`).

Trained Hugging policies stop their walk 1-3 cm short of the person and close their arms on
nothing, at about the time the demonstrations close: they close on what they see, not on the
chest's touch. The expert's demonstrations never show arms closing before that touch, so no
label says what to do there. A recording with an `EarlyClose` makes the executed command
stop the walk and close the arms partway as the chest nears the person, for a while, while
the expert's labels go on saying "walk on, arms open" until the chest is touched
(BENCHMARKS.md, "Hugging: a chunk longer than the reaction, and a close before the touch").
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class EarlyClose:
    """In `share` of the episodes, once the chest's gap to the person falls below `gap_m`,
    the executed walk stops and the arms close along the expert's path at `rate` (of the
    path per second) up to `depth` (or until an arm is within the task's clearance of the
    person), are held there `hold_s`, and open again at `rate` before the walk goes on; each
    range (min, max) is drawn once per episode from the recording's rng."""

    share: float = 0.5
    gap_m: tuple[float, float] = (0.01, 0.06)
    depth: tuple[float, float] = (0.2, 0.6)
    hold_s: tuple[float, float] = (0.3, 1.0)
    rate: float = 0.6

    def draw(self, rng: np.random.Generator) -> tuple[float, float, float]:
        """(gap that starts it, depth, hold) of this episode's early close; the gap is -inf
        in the episodes left alone (no gap is ever below it)."""
        gap = float(rng.uniform(*self.gap_m))
        depth = float(rng.uniform(*self.depth))
        hold = float(rng.uniform(*self.hold_s))
        if rng.random() >= self.share:
            gap = -math.inf
        return gap, depth, hold

    def as_json(self) -> dict[str, float | list[float]]:
        """The setting as a recording's metadata holds it (ranges as lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}
