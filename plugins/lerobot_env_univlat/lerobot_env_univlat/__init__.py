"""The simulated G1 with whole-body skin as a LeRobot env:
`lerobot-eval --env.type univlat --env.task BackTap-v0 --policy.path ...`.

LeRobot imports this package because the distribution's name starts with `lerobot_env_`. The
envs are univlat's Gymnasium ones (`univlat/<Task>-v0`), with two adaptations to LeRobot 0.6.1:
- the skin, a nested `tactile` dict there, becomes top-level `tactile.<device>` keys, since
  LeRobot's observation conversion drops nested dicts other than `pixels`; they reach policies
  as `observation.tactile.<device>`, the keys of univlat's recordings;
- several envs run in spawned processes: forking a process that has rendered hangs in EGL,
  and LeRobot's default is forkserver.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
from gymnasium import spaces
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig

import univlat.sim  # noqa: F401 - registers univlat/<Task>-v0
from univlat.sim.env import CONTROL_HZ, VIEW_NAMES
from univlat.sim.gym_env import ENV_IDS, STATE_DIM, TOKEN_DIM
from univlat.sim.tasks import make_task
from univlat.tactile.layout import jq_garment

TACTILE_KEY = "tactile"


class FlatSkin(gym.ObservationWrapper):
    """`{"tactile": {device: (C,)}}` -> `{"tactile.<device>": (C,)}`, beside pixels and
    agent_pos; everything else (task text, verdict, rendering) passes through."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        spaces_ = dict(env.observation_space.spaces)
        skin = spaces_.pop(TACTILE_KEY, None)
        if skin is not None:
            spaces_.update({f"{TACTILE_KEY}.{d}": s for d, s in skin.spaces.items()})
        self.observation_space = spaces.Dict(spaces_)

    def observation(self, observation: dict) -> dict:
        out = dict(observation)
        for d, counts in out.pop(TACTILE_KEY, {}).items():
            out[f"{TACTILE_KEY}.{d}"] = counts
        return out

    @property
    def task_description(self) -> str:  # what LeRobot's evaluator gives the policy as `task`
        return self.env.unwrapped.task_description


def make_env(task: str, **kwargs: Any) -> gym.Env:
    """One env (module level: a spawned worker imports this module, and so the ids)."""
    return FlatSkin(gym.make(f"univlat/{task}", **kwargs))


@EnvConfig.register_subclass("univlat")
@dataclass
class UniVLaTEnv(EnvConfig):
    """One of the five tasks (BackTap-v0, Sweeping-v0, Basket-v0, Hugging-v0, Cleanup-v0)."""

    task: str = "BackTap-v0"
    fps: int = CONTROL_HZ  # one motion token per 20 ms step
    camera_height: int = 64
    camera_width: int = 64
    render_mode: str = "rgb_array"
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.task not in ENV_IDS:
            raise ValueError(f"env.task: expected one of {sorted(ENV_IDS)}, got {self.task!r}")
        H, W = self.camera_height, self.camera_width
        self.features = {"action": PolicyFeature(FeatureType.ACTION, (TOKEN_DIM,)),
                         "agent_pos": PolicyFeature(FeatureType.STATE, (STATE_DIM,))}
        self.features_map = {"action": "action", "agent_pos": "observation.state"}
        for v in VIEW_NAMES:
            self.features[f"pixels/{v}"] = PolicyFeature(FeatureType.VISUAL, (H, W, 3))
            self.features_map[f"pixels/{v}"] = f"observation.images.{v}"
        for d in jq_garment().devices:
            self.features[f"{TACTILE_KEY}.{d.name}"] = PolicyFeature(FeatureType.STATE,
                                                                     (d.channels,))
            self.features_map[f"{TACTILE_KEY}.{d.name}"] = f"observation.tactile.{d.name}"

    @property
    def episode_length(self) -> int:
        """The task's own time limit: a shorter one would cut the episode before its verdict."""
        return round(make_task(ENV_IDS[self.task]).duration_s * CONTROL_HZ)

    @property
    def package_name(self) -> str:
        return "univlat.sim"

    @property
    def gym_id(self) -> str:
        return f"univlat/{self.task}"

    @property
    def gym_kwargs(self) -> dict:
        return {"render_mode": self.render_mode,
                "camera_size": (self.camera_height, self.camera_width),
                "max_episode_steps": self.episode_length}

    def create_envs(self, n_envs: int, use_async_envs: bool = False
                    ) -> dict[str, dict[int, gym.vector.VectorEnv]]:
        factory = functools.partial(make_env, self.task, **self.gym_kwargs)
        kwargs: dict[str, Any] = {"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP}
        if use_async_envs and n_envs > 1:
            vec = gym.vector.AsyncVectorEnv([factory] * n_envs, context="spawn", **kwargs)
        else:
            vec = gym.vector.SyncVectorEnv([factory] * n_envs, **kwargs)
        return {self.type: {0: vec}}


__all__ = ["FlatSkin", "UniVLaTEnv", "make_env"]
