"""The five simulated tasks as Gymnasium environments, in LeRobot's env conventions, so that
`gym.make("univlat/BackTap-v0")` (and Sweeping, Basket, Hugging, Cleanup) drives the G1 with
skin from any Gymnasium or LeRobot loop, and the loop `univlat sim eval` and `univlat sim
record` run (`univlat.sim.rollout.run_episode`). gymnasium comes with the `sim` extra.

    action       Box(64,) float32 in [-1, 1): one SONIC motion token per 20 ms step (50 Hz)
    observation  {"pixels": {view: (H, W, 3) uint8}, both head cameras (10 Hz, held between),
                  "agent_pos": (46,) float32 proprioception,
                  "tactile": {device: (C,) uint8}, the garment's raw counts (latest 100 Hz
                             sample; zeros before the first)}
    info         "is_success" and "stage_score": the paper's criteria and stage score on the
                 finished episode, given on its last step (False and 0.0 before: a task's
                 checks judge whole episodes), and there "reason" (why it failed, or "ok")
    reward       1.0 on the step that ends a successful episode, else 0.0
    terminated   the task ended early (success settled, or an unrecoverable failure);
    truncated    the task's time limit was reached

The episode's randomisation comes from the reset seed, as in `univlat sim eval`; the MuJoCo
model (and its GL context, for the cameras) is built on the first reset.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

try:
    import gymnasium as gym
    from gymnasium import spaces
except ImportError as err:  # pragma: no cover - depends on the install
    raise ImportError("univlat's Gymnasium environments need gymnasium: "
                      "pip install 'univlat[sim]'") from err

from univlat.sim.decoder import TOKEN_HIGH, TOKEN_LOW
from univlat.sim.env import CONTROL_HZ, VIEW_NAMES, G1SkinEnv, SimSettings
from univlat.sim.tasks import TaskResult, make_task

#: Gymnasium id (without the `univlat/` namespace) -> univlat task name
ENV_IDS = {"BackTap-v0": "backtap", "Sweeping-v0": "sweeping", "Basket-v0": "basket",
           "Hugging-v0": "hugging", "Cleanup-v0": "cleanup"}
STATE_DIM, TOKEN_DIM = 46, 64


class G1TaskEnv(gym.Env):
    """One task of the simulated G1 with whole-body skin (see the module text)."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}

    def __init__(self, task: str = "backtap", render_mode: str | None = None,
                 camera_size: tuple[int, int] = (64, 64), settings: SimSettings | None = None,
                 sim: G1SkinEnv | None = None) -> None:
        """`sim`: an existing simulator to drive (its task and settings), else one is built."""
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode: expected None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        if sim is None:
            sim = G1SkinEnv(make_task(task), settings or SimSettings(
                camera_size=tuple(camera_size)))
        self.sim, settings = sim, sim.settings
        self.task_name = sim.task.name or task
        self.task_description = self.sim.task.instruction  # what LeRobot's evaluator reads
        H, W = settings.camera_size
        obs: dict[str, spaces.Space] = {"agent_pos": spaces.Box(
            -np.inf, np.inf, (STATE_DIM,), np.float32)}
        if settings.camera:
            obs["pixels"] = spaces.Dict({v: spaces.Box(0, 255, (H, W, 3), np.uint8)
                                         for v in VIEW_NAMES})
        if settings.skin:
            obs["tactile"] = spaces.Dict({d.name: spaces.Box(0, 255, (d.channels,), np.uint8)
                                          for d in self.sim.layout.devices})
        self.observation_space = spaces.Dict(obs)
        self.action_space = spaces.Box(TOKEN_LOW, TOKEN_HIGH, (TOKEN_DIM,), np.float32)
        self._last: dict[str, Any] = {}
        self.result: TaskResult | None = None  # the finished episode's verdict

    @property
    def recording_observation(self) -> dict[str, Any]:
        """The last observation in a G1 recording's keys (`observation.state`, ...): what
        univlat's controllers and policies read."""
        return self._last

    def reset(self, *, seed: int | None = None, options: dict | None = None
              ) -> tuple[dict[str, Any], dict[str, Any]]:
        super().reset(seed=seed)
        if seed is None:  # an episode still has a seed: drawn from the env's generator
            seed = int(self.np_random.integers(2**31 - 1))
        self._last, self.result = self.sim.reset(int(seed)), None
        return self._observation(self._last), self._info(final=False)

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], float, bool, bool, dict]:
        token = np.asarray(action, np.float32).reshape(-1)
        if token.shape != (TOKEN_DIM,):
            raise ValueError(f"action: expected a ({TOKEN_DIM},) motion token, got shape "
                             f"{np.shape(action)}")
        if not np.isfinite(token).all():
            raise ValueError("action: the motion token holds NaN or Inf")
        self._last = self.sim.step(token)
        terminated = bool(self.sim.task.done(self.sim))
        truncated = not terminated and self.sim.step_index >= self.sim.max_steps
        info = self._info(final=terminated or truncated)
        reward = 1.0 if (terminated or truncated) and info["is_success"] else 0.0
        return self._observation(self._last), reward, terminated, truncated, info

    def render(self) -> np.ndarray | None:
        """An overview of the robot and its surroundings, (240, 320, 3) uint8."""
        return self.sim.render_overview() if self.render_mode == "rgb_array" else None

    def close(self) -> None:
        self.sim.close()

    # ---------------------------------------------------------------------------------------
    def _observation(self, obs: dict[str, Any]) -> dict[str, Any]:
        """Fresh arrays every call: the camera frame is held between its 10 Hz updates, and a
        caller keeps what it is given."""
        out: dict[str, Any] = {"agent_pos": np.array(obs["observation.state"], np.float32)}
        if "pixels" in self.observation_space.spaces:
            out["pixels"] = {v: np.array(obs[f"observation.images.{v}"], np.uint8)
                             for v in VIEW_NAMES}
        if "tactile" in self.observation_space.spaces:
            out["tactile"] = {d.name: np.array(obs.get(f"observation.tactile.{d.name}",
                                                       np.zeros(d.channels)), np.uint8)
                              for d in self.sim.layout.devices}
        return out

    def _info(self, final: bool) -> dict[str, Any]:
        info: dict[str, Any] = {"is_success": False, "stage_score": 0.0,
                                "task": self.task_description, "seed": self.sim.seed}
        if final:
            self.result = result = self.sim.task.evaluate(self.sim)
            info.update(is_success=bool(result.success), stage_score=float(result.stage_score),
                        reason=result.reason)
        return info


def register_envs() -> None:
    """Register `univlat/<Task>-v0` for every task (idempotent)."""
    for env_id, task in ENV_IDS.items():
        full = f"univlat/{env_id}"
        if full not in gym.registry:
            gym.register(full, entry_point="univlat.sim.gym_env:G1TaskEnv",
                         kwargs={"task": task}, disable_env_checker=True)
