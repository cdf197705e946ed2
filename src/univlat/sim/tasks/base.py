"""What a benchmark task is: scene props, randomisation, a scripted world, an expert, a verdict.

An episode runs as

    params = task.sample(rng)           # randomisation, JSON-serialisable (logged)
    task.build(spec, params)            # add props / people to the scene, then it is compiled
    task.reset(env, params, rng)        # initial state of props, fresh script state
    every control step (50 Hz):
        token = policy(obs) or task.expert(env)
        10 x physics (500 Hz): task.before_physics_step(env); mj_step
        task.after_control_step(env)    # bookkeeping for the verdict
    task.evaluate(env) -> TaskResult

The expert reads privileged state (true contact forces, object poses), never the skin counts
the policy sees, so a demonstration does not teach the policy a shortcut the sensors lack.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np

if TYPE_CHECKING:
    from univlat.sim.env import G1SkinEnv


@dataclass
class Latch:
    """A condition that must hold continuously for `need` seconds."""

    need: float
    since: float | None = None

    def update(self, ok: bool, t: float) -> bool:
        if not ok:
            self.since = None
            return False
        if self.since is None:
            self.since = t
        return t - self.since >= self.need - 1e-9


@dataclass
class TaskResult:
    success: bool
    stages: dict[str, bool] = field(default_factory=dict)  # scored stages, in order
    reason: str = ""  # why it failed (or "ok")
    metrics: dict[str, float] = field(default_factory=dict)

    @property
    def stage_score(self) -> float:
        """Share of scored stages completed, in [0, 1] (the paper's per-rollout stage term)."""
        return sum(self.stages.values()) / len(self.stages) if self.stages else float(
            self.success)

    def to_dict(self) -> dict[str, Any]:
        return {"success": self.success, "stages": self.stages, "reason": self.reason,
                "stage_score": self.stage_score, "metrics": self.metrics}


class Task(ABC):
    name: str = ""
    instruction: str = ""
    duration_s: float = 30.0
    stage_names: tuple[str, ...] = ()
    # where image strips look from (degrees around the robot; 100: its left side), so the
    # touched part of the garment and the toucher are in view
    overview_azimuth: float = 100.0
    # tokens a policy plays open-loop per predicted chunk on this task: the most at which the
    # task's own expert, deciding only at chunk starts, still meets the criteria (measured with
    # `sim eval --policy expert-chunked --execute N`; see BENCHMARKS.md, "Task audit")
    execute_tokens: int = 16
    # chunk length a policy trained for this task predicts (None: the preset's, 40). A decision
    # the expert takes a reaction delay after a touch is in the targets of chunks predicted
    # before that touch whenever the chunk is longer than the delay, so a policy learns to
    # take it on what it sees, before the touch (BENCHMARKS.md, "Hugging: a chunk longer than
    # the reaction, and a close before the touch")
    action_horizon: int | None = None

    @abstractmethod
    def sample(self, rng: np.random.Generator) -> dict[str, Any]:
        """Episode randomisation."""

    def build(self, spec: mujoco.MjSpec, params: dict[str, Any]) -> None:  # noqa: B027 - optional hook
        """Add this task's props to the robot's scene (default: nothing)."""

    @abstractmethod
    def reset(self, env: G1SkinEnv, params: dict[str, Any], rng: np.random.Generator) -> None:
        """Initial state after compilation; clear the per-episode script and bookkeeping."""

    def before_physics_step(self, env: G1SkinEnv) -> None:  # noqa: B027 - optional hook
        """Scripted people and objects (500 Hz): forces via `xfrc_applied`, mocap targets."""

    @abstractmethod
    def expert(self, env: G1SkinEnv) -> np.ndarray:
        """(64,) motion token from privileged state (50 Hz)."""

    def dart_weights(self, env: G1SkinEnv) -> np.ndarray | None:
        """Where a DART recording may perturb the expert now: (20,) weights on the decoder's
        command (base velocity, waist, arms), read right after `expert` decided; None: all of
        it, all the time. A task whose expert is a tight force loop somewhere (a hug's grip)
        keeps the noise out of that phase, where it would only teach failed demonstrations."""
        return None

    def dart_push(self, env: G1SkinEnv, command: np.ndarray, rng: np.random.Generator
                  ) -> np.ndarray:
        """What a DART recording executes now, given the expert's noised (20,) command: a task
        may push it along an error its trained policies are known to make, beyond what small
        noise reaches, so that the demonstrations hold the expert's correction (the label
        stays the expert's clean decision). `rng` is the recording's. Default: unchanged."""
        return command

    def dart_push_setting(self) -> dict[str, Any] | None:
        """What `dart_push` does, as plain JSON values: a DART recording notes it beside its
        noise, and is reused only by a run that asks for the same. None: it pushes nothing."""
        return None

    def demonstration_task(self) -> Task:
        """The task as demonstrations are recorded on it (default: the same task). A task whose
        evaluation is wider than its demonstrations (Hugging: one participant demonstrated,
        two evaluated) returns a narrowed copy."""
        return self

    def after_control_step(self, env: G1SkinEnv) -> None:  # noqa: B027 - optional hook
        """Bookkeeping for `evaluate` (50 Hz)."""

    @abstractmethod
    def evaluate(self, env: G1SkinEnv) -> TaskResult:
        """The paper's success criteria on the finished (or timed-out) episode."""

    def done(self, env: G1SkinEnv) -> bool:
        """End early (success reached and settled, or an unrecoverable failure)."""
        return False
