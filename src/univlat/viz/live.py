"""Live rerun logging of a control loop: a simulated episode (`univlat sim eval --viz`) or
the robot (`univlat deploy --viz`). Each step logs what the policy saw and sent; events mark
chunk boundaries, swaps, held tokens and validity verdicts as they happen."""

from __future__ import annotations

import logging
import queue
import threading
from pathlib import Path
from typing import Any

import numpy as np

from univlat.serve.schema import IMAGE as IMAGE_PREFIX
from univlat.serve.schema import STATE, TACTILE_BASELINE
from univlat.serve.schema import TACTILE as TACTILE_PREFIX
from univlat.tactile.layout import SkinLayout
from univlat.viz.skin_view import SkinGrids, body_points
from univlat.viz.touch_log import TouchLog

log = logging.getLogger(__name__)



def episode_sink(sink: dict[str, Any], seed: int, many: bool) -> dict[str, Any]:
    """One recording per episode: with several episodes a saved file gets `_<seed>` in its
    name, so none overwrites another."""
    if "save" in sink and many:
        path = Path(sink["save"])
        return {"save": path.with_name(f"{path.stem}_{seed}{path.suffix or '.rrd'}")}
    return dict(sink)


class LiveTouchLog:
    """Feeds a TouchLog from a loop's observations (LeRobot-style keys, raw skin counts):
    the skin's baseline is the running mean of its first frames, as the policy calibrates."""

    def __init__(self, log: TouchLog, baseline_frames: int = 10, deadband: float = 2.0) -> None:
        self.log = log
        self.grids = SkinGrids(log.layout, deadband, baseline_frames)

    @classmethod
    def open(cls, layout: SkinLayout, views: tuple[str, ...], name: str,
             sink: dict[str, Any], **kwargs: Any) -> LiveTouchLog:
        return cls(TouchLog.open(layout, views, name=name, **sink), **kwargs)

    def step(self, frame_index: int, t: float, obs: dict[str, Any],
             action: np.ndarray | None, body: Any = None, cameras: bool = True) -> None:
        """One control step; `cameras` False when the camera frames are held ones (a 10 Hz
        camera in a 50 Hz loop), logged once when they were new."""
        log = self.log
        log.set_time(frame_index, t)
        if cameras:
            log.cameras({v: obs[IMAGE_PREFIX + v] for v in log.views if IMAGE_PREFIX + v in obs})
        log.vectors(obs.get(STATE), action)
        frame = {d: obs.get(TACTILE_PREFIX + d) for d in log.layout.device_names}
        if all(f is not None for f in frame.values()):
            log.skin(self.grids.step(frame), body)

    def event(self, kind: str, text: str) -> None:
        self.log.event(kind, text)

    def close(self) -> None:
        self.log.close()


class SimEpisodeViz:
    """run_episode's observer: one recording per episode of a `G1SkinEnv`, the taxels drawn
    where the robot's links are now; the task's events and the outcome logged at the end."""

    def __init__(self, sink: dict[str, Any], many: bool = False) -> None:
        self.sink, self.many = sink, many
        self.live: LiveTouchLog | None = None
        self.env: Any = None

    def start(self, env: Any, seed: int) -> None:
        from univlat.sim.env import VIEW_NAMES

        self.env = env
        self.live = LiveTouchLog.open(env.layout, tuple(VIEW_NAMES),
                                      f"{env.task.name} episode {seed}",
                                      episode_sink(self.sink, seed, self.many))
        self.live.log.set_time(0, 0.0)
        self.live.event("task", f"task: {env.task.instruction}")

    def step(self, env: Any, obs: dict[str, Any], action: np.ndarray) -> None:
        self.live.step(env.step_index, env.time, obs, action, body_points(env),
                       cameras=env.step_index % env.settings.camera_every == 0)

    def event(self, kind: str, text: str) -> None:
        """A controller's event, at the step it is deciding (before `step` logs that step)."""
        if self.live is not None:
            self.live.log.set_time(self.env.step_index, self.env.time)
            self.live.event(kind, text)

    def finish(self, env: Any, result: Any) -> None:
        from univlat.sim.record import task_events

        live = self.live
        for t, name in task_events(env):
            live.log.set_time(round(t * 50), t)
            live.event("task", name)
        live.log.set_time(env.step_index, env.time)
        live.event("task", "success" if result.success else
                   f"failed: {getattr(result, 'reason', '?')}")
        live.close()
        self.live = None


class DeployViz:
    """`univlat deploy --viz`: the robot's loop in rerun. Observations (cameras, state, the
    newest skin frame against the robot's standing baseline) are logged when the loop takes
    one for a request; every token sent is logged on its tick; events as the loop sees them.
    The taxels are drawn on the G1 standing (the real robot's pose is not modelled here).

    The control thread only enqueues: a logging thread does the encoding, so a tick never
    waits on the viewer; when the queue is full (the viewer falls behind) items are dropped
    and counted, never the tick delayed."""

    QUEUE = 256

    def __init__(self, layout: SkinLayout, views: tuple[str, ...], sink: dict[str, Any],
                 deadband: float = 2.0, name: str = "deployment") -> None:
        from univlat.viz.skin_view import standing_body_points

        self.layout, self.deadband = layout, deadband
        self.log = TouchLog.open(layout, views, name=name,
                                 body=standing_body_points(layout), **sink)
        self.grids = SkinGrids(layout, deadband)
        self._frame, self._t = 0, 0.0
        self.dropped = 0
        self._queue: queue.Queue = queue.Queue(maxsize=self.QUEUE)
        self._worker = threading.Thread(target=self._drain, name="univlat-viz", daemon=True)
        self._worker.start()

    # -- the control thread's side: enqueue only
    def _put(self, item: tuple) -> None:
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self.dropped += 1

    def observation(self, frame_index: int, t: float, obs: dict[str, Any]) -> None:
        self._put(("observation", frame_index, t, obs))

    def token(self, frame_index: int, t: float, token: np.ndarray) -> None:
        self._put(("token", frame_index, t, np.array(token, np.float32)))

    def event(self, kind: str, text: str) -> None:
        self._put(("event", kind, text))

    def close(self) -> None:
        self._queue.put(None)
        self._worker.join(timeout=30)
        if self.dropped:
            log.warning("rerun: %d items dropped (the viewer fell behind)", self.dropped)
        self.log.close()

    # -- the logging thread's side
    def _drain(self) -> None:
        while (item := self._queue.get()) is not None:
            kind, *args = item
            if kind == "observation":
                self._observation(*args)
            elif kind == "token":
                self._at(*args[:2])
                self.log.vectors(action=args[2])
            else:
                self.log.set_time(self._frame, self._t)
                self.log.event(*args)

    def _at(self, frame_index: int, t: float) -> None:
        self._frame, self._t = frame_index, t
        self.log.set_time(frame_index, t)

    def _observation(self, frame_index: int, t: float, obs: dict[str, Any]) -> None:
        self._at(frame_index, t)
        self.log.cameras({v: obs[IMAGE_PREFIX + v] for v in self.log.views
                          if IMAGE_PREFIX + v in obs})
        self.log.vectors(obs.get(STATE))
        devices = self.layout.device_names
        if all(TACTILE_PREFIX + d in obs for d in devices):
            newest = {d: np.asarray(obs[TACTILE_PREFIX + d])[-1] for d in devices}
            self.grids.baseline = {d: np.asarray(obs.get(TACTILE_BASELINE + d,
                                                         np.zeros_like(newest[d])), np.float32)
                                   for d in devices}
            self.log.skin(self.grids.step(newest))
