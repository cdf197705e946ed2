"""Asynchronous action chunking with latency compensation, as SONIC's VLA client runs it.

Rules (times in seconds on one monotonic clock, which tests replace by a fake):

- request a chunk when there is none; never while one is pending; otherwise once
  `request_period` has passed since the last result was *consumed*;
- a result is checked first (`ChunkValidator`); a rejected chunk is counted and logged and the
  current chunk keeps playing;
- an accepted chunk starts at index clip(round(delay * rate), 0, H - 1), where delay is the time
  since its observation was taken (the prefix inference consumed is skipped), and is swapped in
  hard; the last token is held when a chunk runs out.

Off by default, as in the paper: `blend_steps` > 0 cross-fades linearly from the old chunk's
continuation into the new one; `ensemble_decay` > 0 plays an exponentially weighted average of
every stored chunk's token for the current time step (temporal ensembling, weight
exp(-decay * age) with age in chunks, newest weighted highest); `rtc` sends what the current
chunk will play from the observation tick on with each request, so the server inpaints the
new chunk onto it (real-time chunking, `model.rtc`).
"""

from __future__ import annotations

import logging
import math
import numbers
from dataclasses import dataclass, field

import numpy as np

from univlat.serve.validity import ChunkValidator, Verdict

log = logging.getLogger(__name__)


@dataclass
class SchedulerSettings:
    horizon: int = 40
    rate_hz: float = 50.0
    request_period_s: float = 0.4
    blend_steps: int = 0
    ensemble_decay: float = 0.0
    ensemble_chunks: int = 4
    rtc: bool = False

    def __post_init__(self) -> None:
        """Refuse values that would turn valid chunks into invalid tokens (an infinite decay
        gives inf * 0 = NaN weights) or stall the loop."""
        def number(name: str, minimum: float, strict: bool = False) -> None:
            value = getattr(self, name)
            ok = (isinstance(value, numbers.Real) and not isinstance(value, bool)
                  and math.isfinite(value)
                  and (value > minimum if strict else value >= minimum))
            if not ok:
                sign = ">" if strict else ">="
                raise ValueError(f"scheduler {name}: expected a finite number {sign} {minimum}, "
                                 f"got {value!r}")

        number("rate_hz", 0.0, strict=True)
        number("request_period_s", 0.0)
        number("ensemble_decay", 0.0)
        for name, minimum in (("horizon", 1), ("blend_steps", 0), ("ensemble_chunks", 1)):
            value = getattr(self, name)
            if (isinstance(value, bool) or not isinstance(value, numbers.Integral)
                    or value < minimum):
                raise ValueError(f"scheduler {name}: expected an integer >= {minimum}, got "
                                 f"{value!r}")


@dataclass
class _Chunk:
    tokens: np.ndarray  # (H, D)
    start_tick: int  # the control tick at which tokens[start] plays
    start: int


@dataclass
class ChunkScheduler:
    settings: SchedulerSettings = field(default_factory=SchedulerSettings)
    validator: ChunkValidator = field(default_factory=ChunkValidator)

    def __post_init__(self) -> None:
        s = self.settings
        if sum(map(bool, (s.blend_steps, s.ensemble_decay, s.rtc))) > 1:
            raise ValueError("scheduler: choose one of blend_steps, ensemble_decay and rtc")
        self.pending = False
        self.last_consumed: float | None = None
        self.tick = 0
        self.chunks: list[_Chunk] = []  # newest last
        self.accepted = self.rejected = self.failed = 0
        self.last_start_index: int | None = None
        self.last_verdict: Verdict | None = None
        self._blend_from: tuple[_Chunk, int] | None = None  # (old chunk, tick of the swap)

    # ---------------------------------------------------------------- requests
    def should_request(self, now: float) -> bool:
        if self.pending:
            return False
        if not self.chunks or self.last_consumed is None:
            return True
        return now - self.last_consumed >= self.settings.request_period_s - 1e-9

    def request_sent(self) -> None:
        self.pending = True

    def request_failed(self, now: float) -> None:
        """The server answered with an error (or none): retry after the request period."""
        self.pending = False
        self.failed += 1
        self.last_consumed = now

    def start_index(self, delay_s: float) -> int:
        return int(np.clip(round(delay_s * self.settings.rate_hz), 0, self.settings.horizon - 1))

    def result_arrived(self, chunk: object, observation_time: float, now: float) -> bool:
        """Consume a result at the current tick; True if it was accepted and swapped in."""
        self.pending = False
        self.last_consumed = now
        verdict = self.validator(chunk)
        self.last_verdict = verdict
        if not verdict.ok:
            self.rejected += 1
            log.warning("chunk rejected by the validity check (%d so far): %s; the current "
                        "chunk keeps playing", self.rejected, verdict.reason)
            return False
        start = self.start_index(now - observation_time)
        new = _Chunk(np.asarray(chunk, np.float32), self.tick, start)
        if self.settings.blend_steps and self.chunks:
            self._blend_from = (self.chunks[-1], self.tick)
        keep = self.settings.ensemble_chunks if self.settings.ensemble_decay else 1
        self.chunks = ([*self.chunks, new])[-keep:]
        self.accepted += 1
        self.last_start_index = start
        return True

    # ---------------------------------------------------------------- playback
    @staticmethod
    def _token_at(chunk: _Chunk, tick: int) -> np.ndarray:
        index = min(chunk.start + tick - chunk.start_tick, len(chunk.tokens) - 1)
        return chunk.tokens[index]

    def current_index(self) -> int | None:
        """Index in the newest chunk of the token played on the last tick."""
        if not self.chunks:
            return None
        c = self.chunks[-1]
        return min(c.start + self.tick - 1 - c.start_tick, len(c.tokens) - 1)

    def holding(self) -> bool:
        """True when the token played on the last tick was past the newest chunk's end (its
        last token held, waiting for the next chunk)."""
        if not self.chunks:
            return False
        c = self.chunks[-1]
        return c.start + self.tick - 1 - c.start_tick >= len(c.tokens)

    def planned_tokens(self) -> np.ndarray | None:
        """(H, D) what the current chunk plays from the tick just played on (its last token
        held): the previous actions real-time chunking inpaints onto."""
        if not self.chunks:
            return None
        c = self.chunks[-1]
        return np.stack([self._token_at(c, self.tick - 1 + k)
                         for k in range(self.settings.horizon)])

    def rtc_request(self, latency_ticks: int) -> dict[str, object]:
        """The request keys of real-time chunking (empty before the first chunk): the plan,
        the steps inference will consume (d), and the steps of the current chunk already played
        (s: its plan runs out H - s steps into the new chunk)."""
        prev = self.planned_tokens()
        if prev is None:
            return {}
        H = self.settings.horizon
        delay = int(np.clip(latency_ticks, 0, H))
        played = int(np.clip(self.current_index() or 0, 0, H - delay))
        return {"rtc.prev_actions": prev, "rtc.delay_steps": delay, "rtc.execute_steps": played}

    def next_token(self) -> np.ndarray | None:
        """The token for this tick (None before the first chunk); then advance one tick."""
        if not self.chunks:
            self.tick += 1
            return None
        newest = self.chunks[-1]
        token = self._token_at(newest, self.tick)
        s = self.settings
        if s.ensemble_decay and len(self.chunks) > 1:
            ages = np.arange(len(self.chunks))[::-1]  # newest has age 0
            w = np.exp(-s.ensemble_decay * ages)
            tokens = np.stack([self._token_at(c, self.tick) for c in self.chunks])
            token = (w[:, None] * tokens).sum(0) / w.sum()
        elif self._blend_from is not None:
            old, swap_tick = self._blend_from
            k = self.tick - swap_tick
            if k >= s.blend_steps:
                self._blend_from = None
            else:
                a = (k + 1) / (s.blend_steps + 1)
                token = (1 - a) * self._token_at(old, self.tick) + a * token
        self.tick += 1
        return np.asarray(token, np.float32)
