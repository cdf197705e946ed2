"""The simulated tasks as Gymnasium environments: the checker passes, the expert succeeds
through `gym.make` with the same verdict as `univlat sim eval`'s loop, and two processes step
a vector of them."""

from __future__ import annotations

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")
pytest.importorskip("mujoco")

import univlat.sim  # noqa: E402,F401 - registers univlat/<Task>-v0
from univlat.sim.gym_env import ENV_IDS, G1TaskEnv  # noqa: E402


def test_every_task_is_registered_with_its_spaces():
    for env_id, task in ENV_IDS.items():
        spec = gym.spec(f"univlat/{env_id}")
        assert spec.kwargs == {"task": task}
    env = gym.make("univlat/Hugging-v0", camera_size=(32, 48))
    space = env.observation_space
    assert space["pixels"]["ego_view_left"].shape == (32, 48, 3)
    assert space["agent_pos"].shape == (46,)
    assert {k: v.shape for k, v in space["tactile"].items()} == {
        d.name: (d.channels,) for d in env.unwrapped.sim.layout.devices}
    assert env.action_space.shape == (64,) and env.action_space.low.min() == -1.0
    assert env.metadata["render_fps"] == 50
    env.close()


def test_the_gymnasium_checker_passes():
    from gymnasium.utils.env_checker import check_env

    env = G1TaskEnv("backtap", render_mode="rgb_array")
    check_env(env, skip_render_check=False)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[-1] == 3
    env.close()


def test_bad_actions_are_refused_by_name():
    env = G1TaskEnv("backtap")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"\(64,\) motion token, got shape \(20,\)"):
        env.step(np.zeros(20, np.float32))
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.full(64, np.nan, np.float32))
    with pytest.raises(ValueError, match="render_mode"):
        G1TaskEnv("backtap", render_mode="human")
    env.close()


def test_the_expert_succeeds_through_gym_make_as_in_sim_eval():
    from univlat.sim.env import G1SkinEnv
    from univlat.sim.rollout import ExpertController, run_episode
    from univlat.sim.tasks import make_task

    env = gym.make("univlat/BackTap-v0")
    sim = env.unwrapped.sim
    obs, info = env.reset(seed=3)
    assert info["is_success"] is False and "reason" not in info
    steps, reward, done = 0, 0.0, False
    while not done:
        obs, reward, terminated, truncated, info = env.step(sim.task.expert(sim))
        done, steps = terminated or truncated, steps + 1
    assert info["is_success"] and info["reason"] == "ok" and reward == 1.0
    assert truncated and steps == 1500  # Back-Tap runs its whole 30 s
    env.close()
    ref = G1SkinEnv(make_task("backtap"))
    rec = run_episode(ref, ExpertController(), 3)
    assert rec.result.success and rec.steps == steps
    assert info["stage_score"] == rec.result.stage_score
    np.testing.assert_array_equal(obs["agent_pos"], ref.observation()["observation.state"]
                                  .astype(np.float32))
    ref.close()


def test_two_processes_step_a_vector_of_envs():
    """Spawned workers: a forked one inherits the parent's EGL state (the tests before this
    one rendered) and hangs creating its own context."""
    envs = gym.make_vec("univlat/BackTap-v0", num_envs=2, vectorization_mode="async",
                        vector_kwargs={"context": "spawn"})
    obs, info = envs.reset(seed=[0, 1])
    assert obs["agent_pos"].shape == (2, 46)
    assert obs["pixels"]["ego_view_right"].shape == (2, 64, 64, 3)
    assert list(info["seed"]) == [0, 1]
    for _ in range(5):
        obs, reward, terminated, truncated, info = envs.step(np.zeros((2, 64), np.float32))
    assert reward.shape == (2,) and not terminated.any() and not truncated.any()
    from univlat.tactile.layout import jq_garment

    assert {k: v.shape for k, v in obs["tactile"].items()} == {
        d.name: (2, d.channels) for d in jq_garment().devices}
    assert obs["tactile"]["torso"].any()  # the skin's baseline counts, sampled at 100 Hz
    envs.close()


def test_rendering_the_overview_leaves_the_observations_alone():
    """LeRobot's evaluator renders a video frame after every step. The overview has its own
    size, and it used to rebuild the one renderer and discard the held 10 Hz camera frames,
    so each step re-made two GL renderers and the policy saw 50 Hz frames."""
    plain = gym.make("univlat/BackTap-v0")
    filmed = gym.make("univlat/BackTap-v0", render_mode="rgb_array")
    rng = np.random.default_rng(0)
    actions = rng.uniform(-0.2, 0.2, (12, 64)).astype(np.float32)
    obs_a, _ = plain.reset(seed=5)
    obs_b, _ = filmed.reset(seed=5)
    sim = filmed.unwrapped.sim
    renderers = []
    for a in actions:
        obs_a = plain.step(a)[0]
        obs_b = filmed.step(a)[0]
        assert filmed.render().shape == (240, 320, 3)
        renderers.append(id(sim._renderer_of(sim.settings.camera_size)))
        for v in obs_a["pixels"]:
            np.testing.assert_array_equal(obs_a["pixels"][v], obs_b["pixels"][v])
    assert len(set(renderers)) == 1  # made once, not once per step
    plain.close()
    filmed.close()
