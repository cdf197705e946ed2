"""Basket Loading: the expert holds and hands back, trivial policies fail, each criterion bites."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

pytest.importorskip("mujoco")

from univlat.sim.env import G1SkinEnv, SimSettings
from univlat.sim.rollout import ExpertController, run_episode, trivial_controllers
from univlat.sim.tasks import make_task
from univlat.sim.tasks.basket import BasketLoading

EXPERT_SEEDS = range(5)
TRIVIAL_SEEDS = range(2)


def make_env() -> G1SkinEnv:
    return G1SkinEnv(BasketLoading(), SimSettings(camera=False))


@pytest.fixture(scope="module")
def expert_runs() -> list[tuple[Any, list[tuple[float, str]]]]:
    env = make_env()
    runs = []
    for seed in EXPERT_SEEDS:
        rec = run_episode(env, ExpertController(), seed)
        runs.append((rec, list(env.task.events)))
    return runs


def test_registry_and_instruction() -> None:
    task = make_task("basket")
    assert isinstance(task, BasketLoading)
    assert task.duration_s == 60.0
    assert task.instruction == "Hold the basket steady while the person loads objects into it."


def test_expert_succeeds(expert_runs) -> None:
    results = [rec.result for rec, _ in expert_runs]
    wins = sum(r.success for r in results)
    assert wins >= 0.9 * len(results), [r.reason for r in results]
    for r in results:
        if r.success:
            assert r.stages == {"secured": True, "held": True, "released": True}
            assert r.metrics["max_displacement_m"] < 0.06
            assert r.metrics["release_s"] < 1.5


def test_events_align_with_the_script(expert_runs) -> None:
    for rec, events in expert_runs:
        names = [name for _, name in events]
        times = [t for t, _ in events]
        kinds = [o["kind"] for o in rec.params["objects"]]
        assert names[0] == "handover" and names[-1] == "remove"
        assert names[1:-1] == [f"place:{k}" for k in kinds]  # the sampled order
        assert times == sorted(times)
        assert rec.result.metrics["events"] == len(events)
        assert rec.result.metrics["placed"] == len(kinds)


@pytest.mark.parametrize("name", ["stand", "walk", "random"])
def test_trivial_controllers_fail(name: str) -> None:
    env = make_env()
    controller = trivial_controllers()[name]
    results = [run_episode(env, controller, seed).result for seed in TRIVIAL_SEEDS]
    assert not any(r.success for r in results), [r.reason for r in results]
    assert all(not r.stages["held"] for r in results)


def test_standing_still_drops_the_basket() -> None:
    env = make_env()
    result = run_episode(env, trivial_controllers()["stand"], 0).result
    assert "basket dropped" in result.reason
    assert env.time < 15.0  # ended early


class _NeverRelease:
    """The expert, blind to the person taking the basket back: it keeps holding."""

    def reset(self, env: G1SkinEnv, seed: int) -> None:
        pass

    def __call__(self, env: G1SkinEnv, obs: dict[str, Any]) -> np.ndarray:
        task = env.task
        t_remove = task.t_remove
        task.t_remove = None
        try:
            return task.expert(env)
        finally:
            task.t_remove = t_remove


def test_holding_on_fails_the_release() -> None:
    env = make_env()
    result = run_episode(env, _NeverRelease(), 1).result
    assert not result.success
    assert result.stages["secured"] and result.stages["held"]
    assert not result.stages["released"]
    assert "not released" in result.reason


def test_an_object_leaving_the_basket_fails() -> None:
    env = make_env()
    env.reset(1)
    task = env.task
    while not any(name.startswith("place:") for _, name in task.events):
        env.step(task.expert(env))
    for _ in range(25):
        env.step(task.expert(env))
    assert not task.done(env)
    _body, qadr, dadr, obj = task.objects[0]
    env.data.qpos[qadr : qadr + 3] += np.array([0.0, 0.6, 0.0])  # knocked out sideways
    env.data.qvel[dadr : dadr + 6] = 0
    env.step(task.expert(env))
    assert task.done(env)
    result = task.evaluate(env)
    assert not result.success
    assert f"object left the basket ({obj['kind']})" in result.reason
