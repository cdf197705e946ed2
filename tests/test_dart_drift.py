"""DART recovery demonstrations and the state-drift analysis (issue 14, step 1)."""

from types import SimpleNamespace

import numpy as np
import pytest

from univlat.eval.drift import drift_report, leave_time, nearest_distance
from univlat.sim.decoder import COMMAND_DIM, encode_command, token_to_command
from univlat.sim.env import SimSettings
from univlat.sim.rollout import DartExpertController
from univlat.tactile.layout import jq_garment


def _fake_env(token: np.ndarray, weights=None, push=None) -> SimpleNamespace:
    return SimpleNamespace(task=SimpleNamespace(
        expert=lambda env: token, dart_weights=lambda env: weights,
        dart_push=push or (lambda env, command, rng: command)))


def test_dart_records_the_clean_decision_and_executes_noise_of_the_asked_std():
    token = encode_command(base_velocity=(0.1, 0.0, 0.0), left_arm=[0.2] * 7)
    env = _fake_env(token)
    ctrl = DartExpertController(sigma=0.05, tau=0.5)
    ctrl.reset(env, seed=3)
    diffs = []
    for _ in range(20_000):
        executed = ctrl(env, {})
        np.testing.assert_array_equal(ctrl.label, token)  # the label is the expert's own
        diffs.append(token_to_command(executed) - token_to_command(token))
    diffs = np.asarray(diffs)
    assert diffs.shape == (20_000, COMMAND_DIM)
    # stationary OU: std sigma in every command dim, correlated over ~tau (25 steps)
    assert np.allclose(diffs.std(0), 0.05, rtol=0.25)
    lag1 = np.corrcoef(diffs[:-1, 0], diffs[1:, 0])[0, 1]
    assert lag1 == pytest.approx(np.exp(-0.02 / 0.5), abs=0.02)


def test_dart_noise_goes_only_where_the_task_lets_it():
    """`Task.dart_weights` scales the noise per command dim, step by step: zero keeps a part of
    the command (or a phase) clean, and the label stays the expert's either way."""
    token = encode_command(base_velocity=(0.1, 0.0, 0.0), left_arm=[0.2] * 7)
    weights = np.zeros(COMMAND_DIM)
    weights[3:] = 1.0  # waist and arms only
    env = _fake_env(token, weights)
    ctrl = DartExpertController(sigma=0.1, tau=0.5)
    ctrl.reset(env, seed=0)
    diffs = np.asarray([token_to_command(ctrl(env, {})) - token_to_command(token)
                        for _ in range(300)])
    np.testing.assert_array_equal(ctrl.label, token)
    np.testing.assert_allclose(diffs[:, :3], 0.0, atol=1e-6)  # the base executed clean
    assert diffs[:, 3:].std() > 0.05
    weights[:] = 0.0  # the task's phase changed: no noise from this step on
    assert np.allclose(token_to_command(ctrl(env, {})), token_to_command(token), atol=1e-6)


def test_the_task_push_is_what_is_executed_and_the_label_stays_clean():
    """`Task.dart_push` gets the noised command and the recording's rng; what it returns is
    executed, while the recorded label is still the expert's own decision."""
    token = encode_command(base_velocity=(0.1, 0.0, 0.0))
    seen = []

    def push(env, command, rng):
        seen.append((command.copy(), rng))
        pushed = command.copy()
        pushed[2] = 0.5  # a yaw rate the expert did not ask for
        return pushed

    env = _fake_env(token, push=push)
    ctrl = DartExpertController(sigma=0.01, tau=0.5)
    ctrl.reset(env, seed=0)
    executed = token_to_command(ctrl(env, {}))
    np.testing.assert_array_equal(ctrl.label, token)
    assert executed[2] == pytest.approx(0.5, abs=1e-5)
    noised, rng = seen[0]
    assert rng is ctrl.rng  # the push draws from the recording's seeded stream
    np.testing.assert_allclose(np.delete(executed, 2), np.delete(noised, 2), atol=1e-5)
    assert 0 < np.abs(noised - token_to_command(token)).max() < 0.1  # it got the noised one


def test_dart_noise_is_reproducible_per_episode_seed():
    token = encode_command()
    env = _fake_env(token)

    def run(seed):
        c = DartExpertController(sigma=0.1)
        c.reset(env, seed)
        return np.stack([c(env, {}) for _ in range(50)])

    np.testing.assert_array_equal(run(1), run(1))
    assert not np.allclose(run(1), run(2))


def test_dart_rejects_bad_settings():
    with pytest.raises(ValueError, match="sigma"):
        DartExpertController(sigma=-0.1)
    with pytest.raises(ValueError, match="tau"):
        DartExpertController(sigma=0.1, tau=0.0)


def test_nearest_distance_matches_brute_force():
    rng = np.random.default_rng(0)
    x, bank = rng.standard_normal((700, 5)), rng.standard_normal((300, 5))
    brute = np.sqrt(((x[:, None, :] - bank[None]) ** 2).sum(-1)).min(1)
    np.testing.assert_allclose(nearest_distance(x, bank, block=128), brute, rtol=1e-5)


def test_leave_time_needs_the_hold_or_the_end():
    t = np.arange(30) / 10
    d = np.zeros(30)
    d[5:8] = 5.0  # 0.3 s above: a blip, not a departure
    d[12:25] = 5.0  # 1.3 s above: leaves at 1.2 s
    assert leave_time(t, d, threshold=1.0, hold_s=1.0) == pytest.approx(1.2)
    d2 = np.zeros(30)
    d2[27:] = 5.0  # above until the rollout ends (it failed there)
    assert leave_time(t, d2, threshold=1.0, hold_s=1.0) == pytest.approx(2.7)
    assert leave_time(t, np.zeros(30), threshold=1.0) is None


def test_drift_report_flags_the_rollout_that_leaves():
    rng = np.random.default_rng(1)
    demos = [rng.normal(0, 1, (100, 4)).astype(np.float32) for _ in range(4)]
    stays = rng.normal(0, 1, (500, 4)).astype(np.float32)  # 50 Hz, 10 s
    drifts = stays.copy()
    drifts[250:] += 8.0  # off the demonstrations from 5 s on
    rep = drift_report(demos, [{"seed": 0, "state": stays, "success": True, "reason": ""},
                               {"seed": 1, "state": drifts, "success": False, "reason": "x"}])
    assert rep.rollouts[0].leaves_at is None
    assert rep.rollouts[1].leaves_at == pytest.approx(5.0)
    assert 0 < rep.threshold < 4
    with pytest.raises(ValueError, match="at least 2"):
        drift_report(demos[:1], [])


class _CountingEnv:
    """Just enough of G1SkinEnv for run_episode: five steps, a constant expert."""

    max_steps, params, seed = 5, {}, None
    settings = SimSettings(camera=False, skin=False)

    def __init__(self, token):
        self.task = SimpleNamespace(
            expert=lambda env: token, dart_weights=lambda env: None, done=lambda env: False,
            dart_push=lambda env, command, rng: command, name="counting", instruction="",
            evaluate=lambda env: SimpleNamespace(success=True, stage_score=1.0, reason="ok"))
        self.layout = jq_garment()
        self.step_index, self.skin_times, self.skin_frames = 0, [0.0], [{}]

    def _obs(self):
        return {"observation.state": np.full(46, self.step_index, np.float32)}

    def reset(self, seed):
        self.step_index, self.seed = 0, seed
        return self._obs()

    def step(self, action):
        self.executed = [*getattr(self, "executed", []), np.asarray(action)]
        self.step_index += 1
        return self._obs()

    def base_pose(self):
        return np.array([0.1 * self.step_index, 0.0, 0.0])


def test_run_episode_records_the_dart_label_not_the_executed_token():
    from univlat.sim.rollout import run_episode

    token = encode_command(base_velocity=(0.2, 0.0, 0.0))
    env = _CountingEnv(token)
    rec = run_episode(env, DartExpertController(sigma=0.2), seed=0, keep_frames=True)
    for frame, executed in zip(rec.frames, env.executed, strict=True):
        np.testing.assert_array_equal(frame["action.motion_token"], token)
        assert not np.allclose(executed, token)
    # the per-step proprio and true base path kept for the drift analysis
    assert rec.states.shape == (5, 46) and rec.base_poses.shape == (5, 3)
    np.testing.assert_allclose(rec.base_poses[:, 0], [0.0, 0.1, 0.2, 0.3, 0.4], atol=1e-6)


def test_a_recording_is_reused_only_with_the_same_dart_noise(tmp_path):
    import json

    from univlat.sim.record import check_recording

    (tmp_path / "meta").mkdir()
    (tmp_path / "meta" / "sim_recording.json").write_text(json.dumps(
        {"task": "sweeping", "kept": 12, "seed": 0, "dart": {"sigma": 0.05, "tau": 0.5}}))
    check_recording(tmp_path, "sweeping", 12, 0, dart_noise=0.05)
    with pytest.raises(ValueError, match=r"DART noise sigma 0\.05, this run asks for 0\.0"):
        check_recording(tmp_path, "sweeping", 12, 0)
    # a recording from before the task's push was noted pushed nothing
    with pytest.raises(ValueError, match=r"DART push None, this run asks for \{'overturn'"):
        check_recording(tmp_path, "sweeping", 12, 0, 0.05, {"overturn": {"share": 0.5}})


def test_a_dart_recording_notes_the_task_push_and_refuses_mixed_ones(tmp_path, monkeypatch):
    """The episodes report the push they were recorded with (a spawned worker would not see a
    setting changed in the parent); the recording keeps it beside its noise and is reused only
    with the same; episodes that disagree leave nothing written."""
    import univlat.sim.record as record
    from univlat.data.lerobot import DatasetError
    from univlat.sim.record import RecordSettings, check_recording, record_dataset

    one = record.episode_arrays("backtap", 0, (16, 16), None, (0.02, 0.5))
    assert one["dart_push"] is None  # Back-Tap pushes nothing
    push = {"overturn": {"share": 1.0, "rate_rad_s": [0.2, 0.3]}}

    def fake(pushes):
        return lambda task, seed, *a: {**one, "seed": seed, "success": True,
                                       "dart_push": pushes(seed)}

    settings = RecordSettings(task="backtap", episodes=2, workers=1, dart_noise=0.02,
                              camera_size=(16, 16), codec="libx264", progress=False)
    monkeypatch.setattr(record, "episode_arrays", fake(lambda seed: push))
    assert record_dataset(tmp_path / "a", settings)["dart"]["push"] == push
    check_recording(tmp_path / "a", "backtap", 2, 0, 0.02, push)
    with pytest.raises(ValueError, match=r"DART push \{'overturn'.*this run asks for None"):
        check_recording(tmp_path / "a", "backtap", 2, 0, 0.02, None)
    monkeypatch.setattr(record, "episode_arrays", fake(lambda seed: push if seed else None))
    with pytest.raises(DatasetError, match="different DART pushes"):
        record_dataset(tmp_path / "b", settings)
    assert not (tmp_path / "b").exists()


def test_the_drift_figure_says_what_was_rolled_out(tmp_path):
    import json

    from univlat.cli_sim import drift_title

    eval_dir = tmp_path / "eval" / "sweeping" / "univlat" / "seed42"
    eval_dir.mkdir(parents=True)
    assert drift_title(eval_dir) == "seed42: state drift"  # no summary: the folder's name
    (eval_dir / "summary.json").write_text(json.dumps({
        "task": "sweeping", "policy": "runs/x/runs/sweeping/univlat/seed42/checkpoint-0007200",
        "episodes": 10, "successes": 3}))
    assert drift_title(eval_dir) == "sweeping, univlat/seed42: state drift (3/10 successful)"
