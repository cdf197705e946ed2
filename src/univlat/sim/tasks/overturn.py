"""A turn that runs on past its heading, for DART recordings (`Task.dart_push`).

Trained Cleanup policies turn to the bin, slow at its heading and then turn on; the expert's
demonstrations never show the robot past that heading. A recording with an `Overturn` makes
the executed turn run on for a while after the expert has stopped, so that its labels show
the way back (BENCHMARKS.md, "Cleanup: a turn that starts again").
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class Overturn:
    """In `share` of the episodes, `pause_s` after the expert stops turning, the executed yaw
    rate is held at `rate_rad_s` (the way the expert turned) for `overrun_s`; each range
    (min, max) is drawn once per episode from the recording's rng."""

    share: float = 0.5
    pause_s: tuple[float, float] = (0.0, 1.5)
    overrun_s: tuple[float, float] = (0.5, 3.0)
    rate_rad_s: tuple[float, float] = (0.15, 0.35)

    def draw(self, now: float, turn_sign: float, rng: np.random.Generator
             ) -> tuple[float, float, float]:
        """(start, end, signed yaw rate) of this episode's overturn, from `now` on; start and
        end are infinite in the episodes left alone."""
        start = now + float(rng.uniform(*self.pause_s))
        end = start + float(rng.uniform(*self.overrun_s))
        if rng.random() >= self.share:
            start = end = math.inf
        return start, end, math.copysign(float(rng.uniform(*self.rate_rad_s)), turn_sign)

    def as_json(self) -> dict[str, float | list[float]]:
        """The setting as a recording's metadata holds it (ranges as lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}
