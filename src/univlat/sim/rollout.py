"""Run one episode with any controller; the trivial controllers the success checks must fail."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from univlat.sim.decoder import TOKEN_DIM, encode_command
from univlat.sim.env import G1SkinEnv
from univlat.sim.tasks.base import TaskResult


class Controller(Protocol):
    def reset(self, env: G1SkinEnv, seed: int) -> None: ...

    def __call__(self, env: G1SkinEnv, obs: dict[str, Any]) -> np.ndarray: ...


class ExpertController:
    """The task's scripted expert (privileged state)."""

    def reset(self, env: G1SkinEnv, seed: int) -> None:
        pass

    def __call__(self, env: G1SkinEnv, obs: dict[str, Any]) -> np.ndarray:
        return env.task.expert(env)


class ChunkedExpertController:
    """The expert acting at a policy's decision rate: it decides at the start of every chunk of
    `execute` control steps and its token is held through the chunk (a policy plays its chunk
    open-loop the same way). Whether a task's expert still succeeds so tells whether the task
    tolerates chunked execution at all (issue 14's first question)."""

    def __init__(self, execute: int = 16) -> None:
        self.execute = execute

    def reset(self, env: G1SkinEnv, seed: int) -> None:
        self.token: np.ndarray | None = None

    def __call__(self, env: G1SkinEnv, obs: dict[str, Any]) -> np.ndarray:
        if self.token is None or env.step_index % self.execute == 0:
            self.token = np.asarray(env.task.expert(env), np.float32)
        return self.token


class ConstantController:
    def __init__(self, token: np.ndarray) -> None:
        self.token = np.asarray(token, np.float32)

    def reset(self, env: G1SkinEnv, seed: int) -> None:
        pass

    def __call__(self, env: G1SkinEnv, obs: dict[str, Any]) -> np.ndarray:
        return self.token


class RandomController:
    """Uniform random tokens in [-1, 1), held for `hold` control steps."""

    def __init__(self, hold: int = 25) -> None:
        self.hold = hold

    def reset(self, env: G1SkinEnv, seed: int) -> None:
        self.rng = np.random.default_rng(seed + 7919)
        self.token = np.zeros(TOKEN_DIM, np.float32)

    def __call__(self, env: G1SkinEnv, obs: dict[str, Any]) -> np.ndarray:
        if env.step_index % self.hold == 0:
            self.token = self.rng.uniform(-1, 1, TOKEN_DIM).astype(np.float32)
        return self.token


def trivial_controllers() -> dict[str, Controller]:
    """Always stand, always walk forward, random: what no task may reward."""
    return {"stand": ConstantController(encode_command()),
            "walk": ConstantController(encode_command(base_velocity=(0.3, 0.0, 0.0))),
            "random": RandomController()}


@dataclass
class EpisodeRecord:
    seed: int
    params: dict[str, Any]
    result: TaskResult
    steps: int
    frames: list[dict[str, Any]] = field(default_factory=list)  # observations (+ "action")
    skin_times: np.ndarray | None = None
    skin_frames: list[dict[str, np.ndarray]] | None = None
    snapshots: list[np.ndarray] = field(default_factory=list)  # third-person images
    # per snapshot: {"t": seconds, "touched": skin devices pressed at that moment}
    snapshot_notes: list[dict[str, Any]] = field(default_factory=list)


TOUCH_COUNTS = 20  # a taxel this far above its first reading counts as touched (a strip label)


def touched_devices(env: G1SkinEnv) -> list[str]:
    """Skin devices with a taxel pressed now (the newest raw frame against the episode's
    first, standing one): what a strip marks on its tiles."""
    if not env.skin_frames:
        return []
    first, now = env.skin_frames[0], env.skin_frames[-1]
    return [d for d in now
            if (now[d].astype(np.int16) - first[d].astype(np.int16)).max() > TOUCH_COUNTS]


def run_episode(env: G1SkinEnv, controller: Controller, seed: int, keep_frames: bool = False,
                snapshot_every: float = 0.0,
                on_step: Callable[[int], None] | None = None) -> EpisodeRecord:
    """Reset with `seed`, run until the task's timeout or `done`, evaluate."""
    obs = env.reset(seed)
    controller.reset(env, seed)
    frames, snaps, notes = [], [], []
    snap_steps = round(snapshot_every * 50) if snapshot_every else 0
    for k in range(env.max_steps):
        action = np.asarray(controller(env, obs), np.float32)
        if keep_frames:
            frames.append({**obs, "action.motion_token": action})
        if snap_steps and k % snap_steps == 0:
            snaps.append(env.render_overview())
            notes.append({"t": round(env.time, 2), "touched": touched_devices(env)})
        obs = env.step(action)
        if on_step is not None:
            on_step(k)
        if env.task.done(env):
            break
    result = env.task.evaluate(env)
    return EpisodeRecord(seed, env.params, result, env.step_index, frames,
                         np.asarray(env.skin_times) if keep_frames else None,
                         env.skin_frames if keep_frames else None, snaps, notes)
