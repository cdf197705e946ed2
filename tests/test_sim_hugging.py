"""Human-Robot Hugging: the expert hugs and lets go, trivial policies fail, each criterion bites."""

from __future__ import annotations

import numpy as np
import pytest

from univlat.sim.decoder import command_to_token, token_to_command
from univlat.sim.env import G1SkinEnv, SimSettings
from univlat.sim.robot import ARM_JOINTS, WAIST_JOINTS
from univlat.sim.rollout import ExpertController, run_episode, trivial_controllers
from univlat.sim.tasks import make_task
from univlat.sim.tasks.hugging import REACTION_S, HumanRobotHugging


def make_env(task: HumanRobotHugging | None = None) -> G1SkinEnv:
    return G1SkinEnv(task or HumanRobotHugging(), SimSettings(camera=False))


class HoldOn:
    """The expert until it would let go, then the last hug token forever."""

    def reset(self, env, seed: int) -> None:
        self.last = None

    def __call__(self, env, obs) -> np.ndarray:
        task = env.task
        if task.disengage_t is not None and env.time >= task.disengage_t + REACTION_S - 0.03:
            return self.last
        self.last = task.expert(env)
        return self.last


class Squeeze:
    """The expert, but it keeps tightening its arms once the hug is on."""

    def reset(self, env, seed: int) -> None:
        pass

    def __call__(self, env, obs) -> np.ndarray:
        token = env.task.expert(env)
        if env.task.phase == "hold":
            env.task.grip = {k: min(1.0, v + 0.01) for k, v in env.task.grip.items()}
        return token


class WaveHands:
    """The expert, but it waves both wrists (0.25 rad at 2 Hz) during the hold."""

    def reset(self, env, seed: int) -> None:
        pass

    def __call__(self, env, obs) -> np.ndarray:
        token = env.task.expert(env)
        if env.task.phase == "hold":  # wrist yaw of both arms, in command space
            u = token_to_command(token)
            u[[12, 19]] += 0.25 / 1.5 * np.sin(2 * np.pi * 2.0 * env.time)
            token = command_to_token(u)
        return token


def test_registry_and_participants():
    assert isinstance(make_task("hugging"), HumanRobotHugging)
    demo, evaluation = HumanRobotHugging(participants=(0,)), HumanRobotHugging()
    rng = np.random.default_rng(0)
    assert {demo.sample(rng)["participant"] for _ in range(20)} == {0}
    assert {evaluation.sample(rng)["participant"] for _ in range(20)} == {0, 1}


def test_demonstrations_are_recorded_with_one_participant():
    """The paper's protocol: one participant demonstrated, two evaluated. Seed 0 draws the
    wider participant for evaluation; its recording is of the demonstrated one."""
    from univlat.sim.record import episode_arrays

    env = make_env()
    env.reset(0)
    assert env.params["participant"] == 1
    assert make_task("hugging").demonstration_task().participants == (0,)
    episode = episode_arrays("hugging", 0, (16, 16))
    assert episode["params"]["participant"] == 0 and episode["success"]


def test_dart_noise_goes_to_the_arms_on_the_walk_up_and_the_walk_in_the_embrace():
    """A DART recording perturbs the waist and arms during the walk-up only (the grip is a
    force loop), and during the embrace only the forward speed, at BASE_DART_WEIGHT of sigma,
    so the demonstrations hold the corrections of a base pushed on or off the person."""
    from univlat.sim.rollout import DartExpertController

    env = make_env(HumanRobotHugging(participants=(0,)))
    ctrl = DartExpertController(sigma=0.1)

    class Probe:
        def reset(self, env, seed):
            ctrl.reset(env, seed)
            self.rows = []

        def __call__(self, env, obs):
            token = ctrl(env, obs)
            diff = token_to_command(token) - token_to_command(ctrl.label)
            task = env.task
            self.rows.append((task.touch_t is None, task.phase in ("close", "hold"), diff))
            return token

    probe = Probe()
    result = run_episode(env, probe, seed=1).result
    walk_up = np.array([w for w, _, _ in probe.rows])
    embrace = np.array([e for _, e, _ in probe.rows])
    diffs = np.stack([d for _, _, d in probe.rows])
    assert walk_up.any() and embrace.any()
    np.testing.assert_allclose(diffs[:, 1:3], 0.0, atol=1e-6)  # never sideways or turning
    np.testing.assert_allclose(diffs[walk_up, 0], 0.0, atol=1e-6)
    assert np.abs(diffs[walk_up, 3:]).max() > 0.05
    np.testing.assert_allclose(diffs[embrace, 3:], 0.0, atol=1e-6)
    assert 0.005 < np.abs(diffs[embrace, 0]).max() < 0.3 * 0.1 * 5
    np.testing.assert_allclose(diffs[~walk_up & ~embrace], 0.0, atol=1e-6)
    assert result.success, result.reason


class PushedInTheHug:
    """The expert, with 0.03 m/s more forward speed for 0.5 s once the hug holds."""

    def reset(self, env, seed: int) -> None:
        self.hold_t = None
        self.labels = []

    def __call__(self, env, obs) -> np.ndarray:
        task = env.task
        token = task.expert(env)
        u = token_to_command(token)
        self.labels.append((env.time, task.phase, u[0] * 0.6))
        if task.phase == "hold" and self.hold_t is None:
            self.hold_t = env.time
        if self.hold_t is not None and env.time < self.hold_t + 0.5:
            u[0] += 0.03 / 0.6
        return command_to_token(u)


def test_expert_holds_its_base_where_the_walk_stopped():
    """Pushed towards the person during the hug, the expert steps back to where its walk
    stopped (a correction a DART demonstration records), then stands: it never walks on."""
    env = make_env()
    ctrl = PushedInTheHug()
    result = run_episode(env, ctrl, seed=1).result
    task = env.task
    push_end = ctrl.hold_t + 0.5
    after = [(t, vx) for t, phase, vx in ctrl.labels
             if push_end <= t < task.disengage_t and phase in ("close", "hold")]
    assert min(vx for _, vx in after) < -0.005  # it steps back after the push
    assert max(vx for _, vx in after) < 1e-3  # and never forward
    back = np.hypot(*(env.base_pose()[:2] - task.stop_xy))
    assert back < 0.01, back
    assert result.success, result.reason


def test_nothing_after_the_hug_looks_like_the_walk_up():
    """After the hug the arms open wider and lower than the ring they walked up with: no
    commanded arm pose from the end of the let-go on lies near the walk-up's raise path. And
    by the time the arms are back at nominal the person has walked beyond any episode's start
    (0.7-1.1 m ahead): at a 0.3 m/s leave they were 0.55 m ahead, and trained policies walked
    after them (BENCHMARKS.md, "Hugging: a leave that looks like a start")."""
    from univlat.sim.tasks.hugging import _OPEN

    env = make_env()

    class Arms:
        def reset(self, env, seed):
            self.rows, self.ahead = [], []

        def __call__(self, env, obs):
            token = env.task.expert(env)
            self.rows.append((env.task.phase, token_to_command(token)[6:13] * 1.5))
            if env.task.phase == "stand":
                self.ahead.append(env.task.person_in_robot_frame(env)[0])
            return token

    arms = Arms()
    result = run_episode(env, arms, seed=2).result
    assert result.success, result.reason
    ring_path = np.stack([b * _OPEN for b in np.linspace(0.0, 1.0, 201)])
    lowering = [q for phase, q in arms.rows if phase == "lower"]
    assert lowering
    for q in lowering:
        if np.abs(q).max() > 0.4:  # raised: not yet near the nominal pose both share
            assert np.linalg.norm(ring_path - q, axis=1).min() > 0.2
    assert arms.ahead
    assert min(arms.ahead) > 1.1 + 0.2, min(arms.ahead)


def test_expert_closes_faster_than_a_policys_command_error():
    """Mid-close the expert's elbow command leads the measured elbow by well over a trained
    policy's command error (about 0.017 rad RMS): at half this speed the lead was 0.02 rad
    and the policy stalled mid-close (BENCHMARKS.md, "Hugging: a close too slow to learn")."""
    from univlat.sim.decoder import ARM_SCALE
    from univlat.sim.robot import JOINT_NAMES, nominal_pose

    env = make_env(HumanRobotHugging(participants=(0,)))
    joint = JOINT_NAMES.index("left_elbow_joint")
    nominal = nominal_pose()[joint]
    leads = []

    class Elbow:
        def reset(self, env, seed):
            pass

        def __call__(self, env, obs):
            token = env.task.expert(env)
            command = token_to_command(token)[9] * ARM_SCALE  # left elbow, rad from nominal
            measured = env.data.qpos[env.handles.qpos[joint]] - nominal
            if env.task.phase == "close" and 0.4 < command < 1.0:
                leads.append(command - measured)
            return token

    result = run_episode(env, Elbow(), seed=1).result
    assert result.success, result.reason
    assert len(leads) > 10
    assert np.median(leads) > 0.035, np.median(leads)


def test_expert_succeeds():
    env = make_env()
    results, touched = [], []
    for seed in range(5):
        results.append(run_episode(env, ExpertController(), seed).result)
        touched.append(env.task.touch_t is not None)  # touch, not a distance, ended the walk
    assert all(touched)
    wins = sum(r.success for r in results)
    assert wins >= 0.9 * len(results), [r.reason for r in results]
    ok = [r for r in results if r.success]
    assert all(r.metrics["peak_force_n"] < 45 and r.metrics["release_s"] < 1.0 for r in ok)
    assert {r.metrics["radius_m"] for r in results} == {0.13, 0.17}  # both participants


@pytest.mark.parametrize("name", ["stand", "walk", "random"])
def test_trivial_controllers_fail(name):
    env = make_env()
    controller = trivial_controllers()[name]
    results = [run_episode(env, controller, seed).result for seed in range(2)]
    assert sum(r.success for r in results) == 0, [r.reason for r in results]
    assert all(not r.stages["embrace"] for r in results)


def test_skin_feels_the_embrace():
    """The chest skin lights when the walk-up ends, before the arms close (the cue a policy
    needs to stop walking); both sleeves and the chest read well above baseline in the hug."""
    env = make_env()
    env.reset(3)
    task = env.task
    device, channels = env.skin.patch_channels("chest")
    chest_lit_t = None
    while task.embrace_t is None or env.time < task.embrace_t + 1.5:
        env.step(task.expert(env))
        assert env.time < 20
        frame = env.skin_frames[-1]
        if task.phase == "approach":  # arms still open: only the chest may feel the person
            assert frame["left_arm"].max() < 25 and frame["right_arm"].max() < 25
            if chest_lit_t is None and frame[device][channels].max() > 25:
                chest_lit_t = env.time
    assert task.touch_t is not None and chest_lit_t is not None  # felt before closing
    assert abs(chest_lit_t - task.touch_t) < 0.1  # the skin lights with the true touch
    frame = env.skin_frames[-1]
    assert frame["left_arm"].max() > 30 and frame["right_arm"].max() > 30
    assert frame[device][channels].max() > 25


def test_the_walk_stops_only_on_a_touch_the_chest_skin_shows():
    """Under a DART recording's noise the torso may meet the person first at the garment's top
    edge, 3 cm above the chest patch: on seed 1 the torso link bore 45 N and the skin read
    nothing, yet the expert stopped and closed, a decision without a cue. The expert stops
    on the force the chest patch's taxels bear, so the chest skin has lit before the close."""
    from univlat.sim.rollout import DartExpertController

    env = make_env(HumanRobotHugging(participants=(0,)))
    ctrl = DartExpertController(sigma=0.1)
    env.reset(1)
    ctrl.reset(env, 1)
    task = env.task
    device, channels = env.skin.patch_channels("chest")
    obs = None
    first = None
    lit = 0.0
    while task.phase == "approach":
        env.step(ctrl(env, obs))
        assert env.time < 20
        frame = env.skin_frames[-1][device][channels].astype(float)
        first = frame if first is None else first
        lit = max(lit, float((frame - first).max()))
    assert task.touch_t is not None
    assert lit > 25, f"the chest skin read at most {lit:.0f} counts before the close"


def test_no_chunk_predicted_before_the_chest_touches_holds_the_stop_or_the_close():
    """A policy is trained on chunks of `action_horizon` expert labels from each step. Every
    chunk that starts before the chest's touch must be walk-on labels only: a chunk that held
    the stop or the close would teach a policy to take them on what it sees, before the touch
    (as at the preset's 40 tokens, 0.8 s, against the expert's 0.2 s reaction)."""
    task = HumanRobotHugging(participants=(0,))
    env = make_env(task)
    labels = []  # (touch registered, walking on with arms open)

    class LoggedExpert:
        def reset(self, env, seed: int) -> None:
            pass

        def __call__(self, env, obs) -> np.ndarray:
            token = env.task.expert(env)
            walking = token_to_command(token)[0] > 0 and max(env.task.grip.values()) == 0.0
            labels.append((env.task.touch_t is not None, walking))
            return token

    result = run_episode(env, LoggedExpert(), seed=0).result
    assert result.success, result.reason
    touched = np.array([t for t, _ in labels])
    walking = np.array([w for _, w in labels])
    first_touch = int(np.argmax(touched))
    assert touched.any() and walking[:first_touch].all()
    H = task.action_horizon
    assert task.execute_tokens <= H
    assert walking[:first_touch - 1 + H].all()  # the last chunk started before the touch
    assert not walking[first_touch:first_touch + 40].all()  # a 40-token chunk held the stop


def test_holding_on_fails():
    """Arms that stay closed when the person leaves: they walk out of the side embrace (the
    module's "interpretation and limits"), and the arms still up fail `stand`."""
    env = make_env(HumanRobotHugging(participants=(0,)))
    result = run_episode(env, HoldOn(), 1).result
    assert not result.success
    assert result.stages["embrace"] and not result.stages["stand"], result.reason
    assert "stand: not standing still with arms down" in result.reason


def _hug_log(task: HumanRobotHugging, last_touch_after_leave: float) -> None:
    """A hand-made log at 50 Hz: a 2 s embrace at 8 N per forearm, the person leaving at 3 s,
    an arm link touching until `last_touch_after_leave` s later, then standing still."""
    t = np.arange(0, 9.0, 0.02)
    hug = (t >= 1.0) & (t < 3.0)
    touch = (t >= 1.0) & (t <= 3.0 + last_touch_after_leave + 1e-9)
    task.params = {"radius": 0.13}
    task.embrace_t, task.disengage_t = 1.0, 3.0
    task.log = {"t": list(t), "fl": list(8.0 * hug), "fr": list(8.0 * hug),
                "chest": list(2.0 * hug), "total": list(16.0 * touch), "arms_touch": list(touch),
                "arm_speed": [0.1] * len(t), "base": [np.zeros(3)] * len(t),
                "q_upper": [np.zeros(len(WAIST_JOINTS) + len(ARM_JOINTS))] * len(t)}


@pytest.mark.parametrize(("last_touch", "released"), [(1.46, True), (1.52, False)])
def test_release_is_no_arm_touch_from_1_5_s_after_the_leave(last_touch, released):
    task = HumanRobotHugging()
    _hug_log(task, last_touch)
    checks, notes, metrics = task._checks()
    assert checks["embrace"] and checks["gentle"] and checks["smooth"]
    assert checks["release"] is released, notes["release"]
    assert checks["stand"] is released  # standing is only possible once released
    assert metrics["release_s"] == pytest.approx(last_touch, abs=0.02)


def test_squeezing_fails_gentle():
    result = run_episode(make_env(), Squeeze(), 0).result
    assert not result.success
    assert "gentle: peak force" in result.reason


def test_waving_fails_smooth_only():
    result = run_episode(make_env(), WaveHands(), 0).result
    assert not result.success
    assert [k for k, ok in result.stages.items() if not ok] == ["smooth"], result.reason
    assert result.metrics["hold_arm_speed"] > 1.0
