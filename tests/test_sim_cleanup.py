"""Composed Cleanup: the expert solves it, trivial controllers do not, each criterion bites.

Full 180 s episodes without a camera. The expert ends after ~50 s simulated (3-4 s wall on an
idle core, 12 s on a busy 2-core box); stand and walk run the whole 180 s, so the file runs
four expert seeds and one of each trivial controller: the success rates over more seeds are
in the task's report.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from univlat.sim.decoder import BASE_SCALE, encode_command, token_to_command
from univlat.sim.env import G1SkinEnv, SimSettings
from univlat.sim.rollout import (
    DartExpertController,
    ExpertController,
    run_episode,
    trivial_controllers,
)
from univlat.sim.tasks import make_task
from univlat.sim.tasks.cleanup import BIN_R, ComposedCleanup, turn_to_bin
from univlat.sim.tasks.overturn import Overturn

EXPERT_SEEDS = range(4)
TRIVIAL_SEEDS = {"stand": (0,), "walk": (0,), "random": (0,)}


@pytest.fixture(scope="module")
def env() -> G1SkinEnv:
    return G1SkinEnv(ComposedCleanup(), SimSettings(camera=False))


def test_registered_and_stages() -> None:
    task = make_task("cleanup")
    assert isinstance(task, ComposedCleanup)
    assert task.stage_names == ("sweep", "lift", "carry")
    assert task.duration_s == 180.0


def test_the_turn_to_the_bin_is_the_same_in_every_episode() -> None:
    """The bin is behind the robot when the carry begins, out of the camera's view, so which
    way and how far the expert turns must not depend on where the bin was drawn: a choice on
    privileged state that no observation shows cannot be learnt from demonstrations."""
    task = ComposedCleanup()
    rng = np.random.default_rng(0)
    turns = np.degrees([turn_to_bin(task.sample(rng)) for _ in range(500)])
    span = f"{turns.min():.0f}..{turns.max():.0f} deg"
    assert (turns > 0).all() or (turns < 0).all(), f"turns both ways: {span}"
    assert np.ptp(turns) < 20.0, f"turns spread {np.ptp(turns):.0f} deg"
    assert (np.abs(turns) > 60).all()  # the bin is behind the robot: a real turn, always


def test_expert_succeeds(env: G1SkinEnv) -> None:
    results = [run_episode(env, ExpertController(), seed).result for seed in EXPERT_SEEDS]
    wins = [r.success for r in results]
    assert sum(wins) >= 0.9 * len(wins), [(r.reason, r.stages) for r in results]
    for r in results:
        assert list(r.stages) == ["sweep", "lift", "carry"]
        if r.success:
            assert r.stage_score == 1.0 and r.reason == "ok"
            assert r.metrics["box_to_bin_m"] < BIN_R


@pytest.mark.heavy  # whole 180 s episodes: about a minute each on a 2-core box
@pytest.mark.parametrize("name", ["stand", "walk", "random"])
def test_trivial_controllers_fail(env: G1SkinEnv, name: str) -> None:
    controller = trivial_controllers()[name]
    for seed in TRIVIAL_SEEDS[name]:
        r = run_episode(env, controller, seed).result
        assert not r.success, (name, seed, r.reason)
        assert r.stage_score == 0.0, (name, seed, r.stages)


def _teleport(env: G1SkinEnv, body: int, pos: np.ndarray) -> None:
    task = env.task
    qadr, dadr = task._free[body]
    env.data.qpos[qadr:qadr + 3] = pos
    env.data.qvel[dadr:dadr + 6] = 0


def test_rubbish_on_the_floor_fails_and_ends(env: G1SkinEnv) -> None:
    env.reset(3)
    task = env.task
    _teleport(env, task.pieces[0], np.array([-0.3, 0.6, 0.05]))
    for _ in range(100):
        env.step(encode_command())
        if task.done(env):
            break
    assert task.done(env)
    r = task.evaluate(env)
    assert not r.success and r.reason == "rubbish dropped outside the box"
    assert r.stages == {"sweep": False, "lift": False, "carry": False}


def test_box_on_the_floor_fails_and_ends(env: G1SkinEnv) -> None:
    env.reset(4)
    task = env.task
    _teleport(env, task.box, np.array([0.3, -1.2, 0.1]))
    for _ in range(100):
        env.step(encode_command())
        if task.done(env):
            break
    r = task.evaluate(env)
    assert task.done(env) and not r.success and r.reason == "box dropped outside the bin"


def test_box_put_in_the_bin_without_the_stages_is_no_success(env: G1SkinEnv) -> None:
    """Sequential stages: rubbish dropped into the box after it was put in the bin by hand
    scores nothing (the sweep must fill the box where it stands on the lower table)."""
    env.reset(5)
    task = env.task
    bx, by = task.bin_xy
    _teleport(env, task.box, np.array([bx, by, 0.2]))
    for k, b in enumerate(task.pieces):
        _teleport(env, b, np.array([bx + 0.05 * (k - 2), by, 0.4]))
    for _ in range(150):
        env.step(encode_command())
    r = task.evaluate(env)
    assert not r.success and r.stage_score == 0.0
    assert r.reason.startswith("sweep")


def test_the_recording_overturns_half_its_episodes_by_default() -> None:
    """The benchmark's DART recording carries the overturn (`Overturn`'s defaults)."""
    assert ComposedCleanup().overturn == Overturn(0.5, (0.0, 1.5), (0.5, 3.0), (0.15, 0.35))


def test_without_the_overturn_the_push_leaves_the_command_alone() -> None:
    """`overturn = None`: the plain DART recording, the noised command untouched in every
    phase, the walk included."""
    task = ComposedCleanup()
    task.overturn = None
    command = np.linspace(-0.5, 0.5, 20)
    for phase in ("turn", "walk", "align"):
        task.phase = phase
        assert task.dart_push(None, command, np.random.default_rng(0)) is command
    assert task.dart_push_setting() is None


def test_the_overturn_setting_is_what_a_recording_notes() -> None:
    """As JSON values (the ranges as lists), so that a recording's metadata read back compares
    equal to a run's ask."""
    task = ComposedCleanup()
    task.overturn = Overturn(0.25, (0.0, 1.0), (0.5, 2.0), (0.1, 0.2))
    setting = task.dart_push_setting()
    assert setting == {"overturn": {"share": 0.25, "pause_s": [0.0, 1.0],
                                    "overrun_s": [0.5, 2.0], "rate_rad_s": [0.1, 0.2]}}
    assert json.loads(json.dumps(setting)) == setting


class _Recorder(DartExpertController):
    """DART expert that keeps, per control step, the phase, the label and what it executed."""

    def __call__(self, env, obs):
        executed = super().__call__(env, obs)
        self.steps.append((env.task.phase, env.time, token_to_command(self.label),
                           token_to_command(executed), env.base_pose()[2]))
        return executed

    def reset(self, env, seed):
        super().reset(env, seed)
        self.steps = []


def test_an_overturn_turns_on_after_the_stop_and_the_labels_turn_back(env: G1SkinEnv) -> None:
    """With `overturn`, a pause after the expert has stopped turning to the bin, what is
    executed turns on at the drawn rate for the drawn time while the labels turn back (the
    correction a policy that starts turning again needs); the expert still succeeds."""
    pause, overrun, rate = 0.5, 1.5, 0.3
    env.task.overturn = Overturn(1.0, (pause, pause), (overrun, overrun), (rate, rate))
    try:
        ctrl = _Recorder(sigma=0.02)
        result = run_episode(env, ctrl, 0).result
    finally:
        del env.task.overturn  # back to the class's setting for the other tests
    assert result.success, result.reason
    walk = [s for s in ctrl.steps if s[0] == "walk"]
    start = walk[0][1] + pause
    paused = [s for s in walk if s[1] < start - 1e-9]
    pushed = [s for s in walk if start - 1e-9 <= s[1] < start + overrun - 1e-9]
    assert len(paused) == round(pause * 50) and len(pushed) == round(overrun * 50)
    for _, _, label, executed, _ in paused:  # the pause: the expert's own walk, noised
        np.testing.assert_allclose(executed, label, atol=0.1)
    wz = rate / BASE_SCALE[2]
    for _, _, label, executed, _ in pushed:
        assert executed[2] == pytest.approx(wz, abs=1e-4)
        np.testing.assert_allclose(np.delete(executed, 2), np.delete(label, 2), atol=0.1)
    assert pushed[-1][2][2] < 0  # by the end of the overturn the label turns back (right)
    yaw = np.unwrap([s[4] for s in ctrl.steps])
    i, j = ctrl.steps.index(walk[0]), ctrl.steps.index(pushed[0])
    assert yaw[i:].max() - yaw[j] > 0.6 * rate * overrun  # it did turn past the bin's heading
    assert abs(yaw[-1] - yaw[i]) < 0.15  # and came back to it
