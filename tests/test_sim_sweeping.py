"""Table Sweeping: the scene, the expert, the trivial controllers and each success criterion.

The expert is checked on seeds 0-9 against the paper's all-five criterion (>= 9 of 10); over
seeds 0-39 it succeeds on about 85 % (see the task's module docstring).
"""

from __future__ import annotations

import numpy as np
import pytest

from univlat.sim.env import G1SkinEnv, SimSettings
from univlat.sim.rollout import run_episode, trivial_controllers
from univlat.sim.tasks.sweeping import OBJECT_NAMES, TableSweeping


@pytest.fixture(scope="module")
def env() -> G1SkinEnv:
    return G1SkinEnv(TableSweeping(), SimSettings(camera=False))


def _expert_until_lifted(env: G1SkinEnv, seed: int) -> dict[str, object]:
    """Run the expert until it has swept and lifted (or the episode ends); forearm skin peak."""
    env.reset(seed)
    task = env.task
    _, fore = env.skin.patch_channels("left_arm")
    fore = fore[len(fore) // 2:]  # rows 8-15: the forearm half of the sleeve
    peak = 0
    for _ in range(env.max_steps):
        env.step(task.expert(env))
        if task.phase == "sweep":
            peak = max(peak, int(env.skin_frames[-1]["left_arm"][fore].max()))
        if task.done(env) or (task.phase == "lift" and env.time > task.phase_t + 1.0):
            break
    return {"result": task.evaluate(env), "forearm_peak": peak}


def test_scene_is_randomised_within_the_documented_ranges() -> None:
    task = TableSweeping()
    heights = []
    for seed in range(20):
        p = task.sample(np.random.default_rng(seed))
        heights.append(p["table_height"])
        assert set(p["objects"]) == set(OBJECT_NAMES)
        ys = [v[1] for v in p["objects"].values()]
        assert min(ys) > 0.0  # every object starts left of the divider
    assert min(heights) >= 0.78 and max(heights) <= 1.02 and np.ptp(heights) > 0.1


@pytest.fixture(scope="module")
def expert_runs(env) -> list[dict[str, object]]:
    return [_expert_until_lifted(env, seed) for seed in range(10)]


def test_expert_presses_the_forearm_safely(expert_runs) -> None:
    """Every expert run keeps the table contact safe and lights the forearm sleeve."""
    for out in expert_runs:
        r = out["result"]
        assert "unsafe" not in r.reason, r.reason
        assert r.stages["forearm_on_table"]
        assert out["forearm_peak"] > 60  # baseline <= 12 counts + noise


def test_expert_meets_the_paper_criterion(expert_runs) -> None:
    """All five objects across, none fallen, safe: on at least 9 of seeds 0-9."""
    wins = sum(out["result"].success for out in expert_runs)
    assert wins >= 9, [out["result"].reason for out in expert_runs]


@pytest.mark.parametrize("name", ["stand", "walk", "random"])
def test_trivial_controllers_fail(env, name) -> None:
    ctrl = trivial_controllers()[name]
    results = [run_episode(env, ctrl, seed).result for seed in range(2)]
    assert sum(r.success for r in results) == 0
    if name == "walk":  # walking into the table is a large unsafe interaction
        assert all("unsafe table contact" in r.reason for r in results)


def _teleport(env: G1SkinEnv, name: str, dy: float = 0.0, dz: float = 0.0) -> None:
    m, d = env.model, env.data
    j = m.joint(f"obj_{name}")
    adr = m.jnt_qposadr[j.id]
    d.qpos[adr + 1] += dy
    d.qpos[adr + 2] += dz
    d.qvel[m.jnt_dofadr[j.id]: m.jnt_dofadr[j.id] + 6] = 0


def test_an_object_off_the_table_fails_at_once(env) -> None:
    env.reset(0)
    _teleport(env, "cup", dz=-0.3)
    env.step(env.task.expert(env))
    assert env.task.done(env)
    r = env.task.evaluate(env)
    assert not r.success and "fell off the table: cup" in r.reason


def test_all_objects_wholly_across_and_settled_is_success(env) -> None:
    env.reset(1)
    task = env.task
    for name in OBJECT_NAMES:
        _teleport(env, name, dy=-0.6)
    stand = trivial_controllers()["stand"]
    for _ in range(100):
        env.step(stand(env, {}))
        if task.done(env):
            break
    assert task.done(env)
    r = task.evaluate(env)
    assert r.success and r.reason == "ok", r.reason
    assert all(r.stages[f"crossed_{n}"] for n in OBJECT_NAMES)


def test_an_object_on_the_divider_has_not_crossed(env) -> None:
    env.reset(2)
    task = env.task
    for name in OBJECT_NAMES:
        _teleport(env, name, dy=-0.6)
    m, d = env.model, env.data
    adr = m.jnt_qposadr[m.joint("obj_cup").id]
    d.qpos[adr + 1] = -0.02  # centre past the line, rim still over it (radius 4 cm)
    env.step(trivial_controllers()["stand"](env, {}))
    r = task.evaluate(env)
    assert not r.success and "not across the divider: cup" in r.reason
