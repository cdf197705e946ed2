"""Run one episode with any controller; the trivial controllers the success checks must fail."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from univlat.data.rollout_trace import TOUCH_COUNTS
from univlat.sim.decoder import (
    COMMAND_DIM,
    TOKEN_DIM,
    command_to_token,
    encode_command,
    token_to_command,
)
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


class DartExpertController:
    """The expert with noise injected into what is executed and its clean decision recorded
    (DART, Laskey et al. 2017): the demonstrations then visit the states just off the
    expert's path that a trained policy's small errors lead to, each labelled with the
    expert's correction, so errors are corrected instead of compounding.

    The noise is an Ornstein-Uhlenbeck process in the decoder's 20-dim command space (base
    velocity, waist, arms; each in [-1, 1]), stationary std `sigma`, correlation time `tau`:
    slow drifts like a policy's, not white jitter the 40 ms joint filter would average away.
    Seeded by the episode, so a recording is reproducible. `label` is the token to record.
    The task may keep the noise off parts of the command or phases (`Task.dart_weights`) and
    push what is executed along a known policy error (`Task.dart_push`)."""

    def __init__(self, sigma: float = 0.05, tau: float = 0.5, control_dt: float = 0.02) -> None:
        if sigma < 0 or tau <= 0:
            raise ValueError(f"DART noise: sigma >= 0 and tau > 0 expected, got sigma={sigma}, "
                             f"tau={tau}")
        self.sigma, self.tau, self.dt = sigma, tau, control_dt

    def reset(self, env: G1SkinEnv, seed: int) -> None:
        self.rng = np.random.default_rng([seed, 0xDA27])
        self.noise = self.rng.standard_normal(COMMAND_DIM) * self.sigma
        self.label: np.ndarray | None = None

    def __call__(self, env: G1SkinEnv, obs: dict[str, Any]) -> np.ndarray:
        self.label = np.asarray(env.task.expert(env), np.float32)
        a = np.exp(-self.dt / self.tau)  # exact OU discretisation: the std stays sigma
        self.noise = a * self.noise + np.sqrt(1 - a * a) * self.sigma * \
            self.rng.standard_normal(COMMAND_DIM)
        weights = env.task.dart_weights(env)  # the task's say on where noise may go now
        noise = self.noise if weights is None else self.noise * weights
        command = env.task.dart_push(env, token_to_command(self.label) + noise, self.rng)
        return command_to_token(command)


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
    # per control step: the proprio the policy saw (T, 46) and, for analysis only, the true
    # base pose (T, 3: x, y, yaw), which no policy observes
    states: np.ndarray | None = None
    base_poses: np.ndarray | None = None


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
                on_step: Callable[[int], None] | None = None,
                observer: Any | None = None) -> EpisodeRecord:
    """Reset with `seed`, run until the task's timeout or `done`, evaluate: through the task's
    Gymnasium environment (`univlat.sim.gym_env`), the one episode loop there is.

    `observer` (a viewer: `univlat.viz.live.SimEpisodeViz`) gets start(env, seed), then
    step(env, obs, action) for every step and finish(env, result)."""
    from univlat.sim.gym_env import G1TaskEnv

    episode = G1TaskEnv(sim=env)
    episode.reset(seed=seed)
    obs = episode.recording_observation
    controller.reset(env, seed)
    if observer is not None:
        observer.start(env, seed)
    frames, snaps, notes, states, poses = [], [], [], [], []
    snap_steps = round(snapshot_every * 50) if snapshot_every else 0
    for k in range(env.max_steps):
        action = np.asarray(controller(env, obs), np.float32)
        if observer is not None:
            observer.step(env, obs, action)
        if keep_frames:  # the demonstrated token: a DART expert's clean decision
            label = getattr(controller, "label", None)
            frames.append({**obs, "action.motion_token": action if label is None else label})
        states.append(obs["observation.state"])
        poses.append(env.base_pose())
        if snap_steps and k % snap_steps == 0:
            snaps.append(env.render_overview())
            notes.append({"t": round(env.time, 2), "touched": touched_devices(env)})
        _, _, terminated, truncated, _ = episode.step(action)
        obs = episode.recording_observation
        if on_step is not None:
            on_step(k)
        if terminated or truncated:
            break
    result = episode.result
    if observer is not None:
        observer.finish(env, result)
    return EpisodeRecord(seed, env.params, result, env.step_index, frames,
                         np.asarray(env.skin_times) if keep_frames else None,
                         env.skin_frames if keep_frames else None, snaps, notes,
                         np.stack(states).astype(np.float32), np.stack(poses).astype(np.float32))
