"""The robot-side deployment loop: a 50 Hz control thread and an inference thread.

Each control tick (absolute deadlines, so jitter never accumulates): consume a finished result
(validity check, latency-compensated start index, hard swap), publish this tick's motion token
(before the first chunk: nothing, SONIC holds its standing token), then ask for a new chunk if
the scheduler says so. Every token passes `TokenGuard` right before it is handed to the sink,
whatever blending, ensembling or RTC made it: one that fails is never sent, the last token
that passed is sent again in its place (nothing, before any), and the event is counted and
logged. The observation for a request is taken on the control thread at the
tick, and its time is what latency compensation measures from. The inference thread only waits
on the policy server, so a slow prediction never delays a tick.
"""

from __future__ import annotations

import gc
import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from univlat.serve.scheduler import ChunkScheduler
from univlat.serve.validity import TokenGuard

log = logging.getLogger(__name__)


class PolicyClient(Protocol):
    def infer(self, observation: dict[str, Any]) -> dict[str, Any]: ...


class TokenSink(Protocol):
    def send_token(self, token: np.ndarray, frame_index: int) -> Any: ...


@dataclass
class LoopStats:
    ticks: int = 0
    missed_ticks: int = 0  # ticks that started more than one period late
    lateness_ms: list[float] = field(default_factory=list)  # tick start - deadline
    tick_work_ms: list[float] = field(default_factory=list)
    requests: int = 0
    inference_ms: list[float] = field(default_factory=list)  # request -> result, round trip
    first_token_delay_ms: list[float] = field(default_factory=list)  # obs -> first token sent
    start_indices: list[int] = field(default_factory=list)
    tokens_sent: int = 0
    tokens_blocked: int = 0  # failed the last check before packing; the previous one was held
    accepted: int = 0
    rejected: int = 0
    failed: int = 0

    def summary(self) -> dict[str, Any]:
        def pct(values: list[float], q: float) -> float | None:
            return float(np.percentile(values, q)) if values else None

        return {"ticks": self.ticks, "missed_ticks": self.missed_ticks,
                "lateness_ms_p50": pct(self.lateness_ms, 50),
                "lateness_ms_p99": pct(self.lateness_ms, 99),
                "lateness_ms_max": max(self.lateness_ms) if self.lateness_ms else None,
                "tick_work_ms_p99": pct(self.tick_work_ms, 99),
                "requests": self.requests, "chunks_accepted": self.accepted,
                "chunks_rejected": self.rejected, "requests_failed": self.failed,
                "inference_ms_p50": pct(self.inference_ms, 50),
                "first_token_delay_ms_p50": pct(self.first_token_delay_ms, 50),
                "first_token_delay_ms_max": (max(self.first_token_delay_ms)
                                             if self.first_token_delay_ms else None),
                "start_index_p50": pct(self.start_indices, 50), "tokens_sent": self.tokens_sent,
                "tokens_blocked": self.tokens_blocked}


@dataclass
class _Result:
    chunk: Any
    observation_time: float
    sent_time: float
    error: str | None = None


class DeploymentLoop:
    def __init__(self, client: PolicyClient, observe: Callable[[float], dict[str, Any]],
                 sink: TokenSink, scheduler: ChunkScheduler | None = None,
                 rate_hz: float = 50.0, clock: Callable[[], float] = time.monotonic,
                 action_key: str = "actions", guard: TokenGuard | None = None,
                 viz: Any | None = None) -> None:
        """`viz` (`univlat.viz.live.DeployViz`): observations, tokens and events logged as
        they happen (swaps, held tokens, rejected chunks, blocked tokens, failed requests)."""
        self.client, self.observe, self.sink = client, observe, sink
        self.viz = viz
        self._t0: float | None = None
        self._held: int | None = None  # the chunk whose run-out was last reported
        self.scheduler = scheduler or ChunkScheduler()
        v = self.scheduler.validator
        self.guard = guard or TokenGuard(v.dim, v.bound)
        self._last_good: np.ndarray | None = None  # the last token that passed the guard
        self.period, self.clock, self.action_key = 1.0 / rate_hz, clock, action_key
        self.stats = LoopStats()
        self.frame_index = 0
        self._requests: queue.Queue = queue.Queue(maxsize=1)
        self._results: queue.Queue = queue.Queue(maxsize=1)
        self._stop = threading.Event()
        self._awaiting_first: float | None = None  # obs time of the chunk just swapped in

    # ---------------------------------------------------------------- inference thread
    def _infer_worker(self) -> None:
        while not self._stop.is_set():
            try:
                obs, t_obs = self._requests.get(timeout=0.05)
            except queue.Empty:
                continue
            sent = self.clock()
            try:
                reply = self.client.infer(obs)
                chunk = reply.get(self.action_key) if isinstance(reply, dict) else None
                if chunk is not None and np.ndim(chunk) == 3 and np.shape(chunk)[0] == 1:
                    chunk = np.asarray(chunk)[0]  # a batched (1, H, D) reply
                result = _Result(chunk, t_obs, sent)
            except Exception as err:  # the server refused or vanished: the loop keeps playing
                result = _Result(None, t_obs, sent, error=f"{type(err).__name__}: {err}")
            self._results.put(result)

    # ---------------------------------------------------------------- control thread
    def tick(self) -> None:
        """One control period's work (public for tests driven by a fake clock)."""
        sch, now = self.scheduler, self.clock()
        if self._t0 is None:
            self._t0 = now
        try:
            result: _Result | None = self._results.get_nowait()
        except queue.Empty:
            result = None
        if result is not None:
            self.stats.inference_ms.append((now - result.sent_time) * 1e3)
            if result.error is not None:
                log.warning("policy request failed: %s", result.error)
                sch.request_failed(now)
                self._say("failed", f"request failed: {result.error}")
            elif sch.result_arrived(result.chunk, result.observation_time, now):
                self.stats.start_indices.append(sch.last_start_index)
                self._awaiting_first = result.observation_time
                self._say("swap", f"chunk {sch.accepted} swapped in at its token "
                          f"{sch.last_start_index} ({1e3 * (now - result.observation_time):.0f}"
                          " ms after its observation)")
            else:
                self._say("rejected", f"chunk rejected: {sch.last_verdict.reason}")
        token = self._guarded(sch.next_token())
        if self.viz is not None and sch.holding() and self._held != sch.accepted:
            self._held = sch.accepted
            self._say("held", f"chunk {sch.accepted} ran out: its last token is held")
        if token is not None:
            if self.viz is not None:
                self.viz.token(self.frame_index, now - self._t0, token)
            self.sink.send_token(token, self.frame_index)
            self.frame_index += 1
            self.stats.tokens_sent += 1
            if self._awaiting_first is not None:
                self.stats.first_token_delay_ms.append((self.clock() - self._awaiting_first)
                                                       * 1e3)
                self._awaiting_first = None
        if sch.should_request(now):
            t_obs = self.clock()
            try:
                obs = self.observe(t_obs)
            except Exception as err:
                log.warning("cannot build an observation: %s", err)
            else:
                if self.viz is not None:
                    self.viz.observation(self.frame_index, t_obs - self._t0, obs)
                if sch.settings.rtc:
                    obs.update(sch.rtc_request(self._latency_ticks()))
                sch.request_sent()
                self.stats.requests += 1
                self._requests.put((obs, t_obs))
        self.stats.accepted, self.stats.rejected = sch.accepted, sch.rejected
        self.stats.failed = sch.failed
        self.stats.ticks += 1

    def _guarded(self, token: np.ndarray | None) -> np.ndarray | None:
        """The token to send this tick: `token` if it passes the guard, else the last one
        that did (None before any)."""
        if token is None:
            return None
        verdict = self.guard(token)
        if verdict.ok:
            self._last_good = np.asarray(token, np.float32).reshape(-1).copy()
            return self._last_good
        self.stats.tokens_blocked += 1
        log.error("token blocked before packing (%d so far): %s; holding the previous token",
                  self.stats.tokens_blocked, verdict.reason)
        self._say("blocked", f"token blocked: {verdict.reason}")
        return self._last_good

    def _say(self, kind: str, text: str) -> None:
        if self.viz is not None:
            self.viz.event(kind, text)

    def _latency_ticks(self) -> int:
        """Inference delay in ticks, from the recent round trips (3 before any)."""
        recent = self.stats.inference_ms[-5:]
        return int(np.ceil(np.median(recent) / (self.period * 1e3))) if recent else 3

    def run(self, duration_s: float | None = None,
            until: Callable[[], bool] | None = None) -> LoopStats:
        """Run ticks at the control rate until `duration_s` passes, `until()` or stop()."""
        worker = threading.Thread(target=self._infer_worker, name="univlat-inference",
                                  daemon=True)
        worker.start()
        froze = freeze_heap() if gc.get_freeze_count() == 0 else False
        start = self.clock()
        k = 0
        try:
            while not self._stop.is_set():
                deadline = start + k * self.period
                _sleep_until(deadline, self.clock)
                begin = self.clock()
                late = begin - deadline
                self.stats.lateness_ms.append(late * 1e3)
                if late > self.period:
                    skipped = int(late // self.period)
                    self.stats.missed_ticks += skipped
                    k += skipped  # do not try to catch up with a burst of ticks
                self.tick()
                self.stats.tick_work_ms.append((self.clock() - begin) * 1e3)
                k += 1
                if duration_s is not None and self.clock() - start >= duration_s:
                    break
                if until is not None and until():
                    break
        finally:
            self._stop.set()
            worker.join(timeout=5)
            if froze:
                gc.unfreeze()
        return self.stats

    def stop(self) -> None:
        self._stop.set()


def freeze_heap() -> bool:
    """Move everything alive now (modules, models, buffers) out of the garbage collector's
    view, so a full collection during the loop walks only what the loop allocates (one such
    collection with a model loaded stalled a tick by ~95 ms). Do it before the robot starts:
    the collection itself holds the GIL for tens of milliseconds."""
    gc.collect()
    gc.freeze()
    return True


def _sleep_until(deadline: float, clock: Callable[[], float], spin_s: float = 0.0015) -> None:
    """Sleep most of the way, then spin the last ~1.5 ms (OS sleep overshoots by ~0.1-1 ms)."""
    while True:
        remaining = deadline - clock()
        if remaining <= 0:
            return
        if remaining > spin_s:
            time.sleep(remaining - spin_s)
        else:
            time.sleep(0)  # yield the GIL to the inference and stream threads while spinning
