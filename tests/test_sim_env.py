"""Decoder stability, the observation contract, Back-Tap's success check, recording."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from univlat.sim.decoder import (
    BASE_SCALE,
    COMMAND_DIM,
    READOUT,
    TOKEN_DIM,
    decode_command,
    encode_command,
)
from univlat.sim.env import G1SkinEnv, SimSettings
from univlat.sim.robot import ARM_JOINTS, JOINT_NAMES, nominal_pose
from univlat.sim.rollout import ExpertController, run_episode, trivial_controllers
from univlat.sim.tasks import make_task
from univlat.sim.tasks.base import Task, TaskResult
from univlat.tactile.layout import jq_garment


class OpenFloor(Task):
    """No script: for decoder tests."""

    name = "open_floor"
    duration_s = 20.0

    def sample(self, rng):
        return {}

    def reset(self, env, params, rng):
        pass

    def expert(self, env):
        return encode_command()

    def evaluate(self, env):
        return TaskResult(True)


def test_encode_command_is_the_decoders_inverse():
    env = G1SkinEnv(OpenFloor(), SimSettings(camera=False, skin=False))
    env.reset(0)
    left = np.array([0.3, 0.2, -0.1, 0.4, 0.0, 0.1, 0.0])
    token = encode_command(base_velocity=(0.3, -0.1, 0.2), waist=(0.1, 0.0, 0.05), left_arm=left)
    assert token.shape == (TOKEN_DIM,) and np.all(np.abs(token) < 1)
    env.decoder.command(token, env.data)
    np.testing.assert_allclose(env.decoder.velocity, [0.3, -0.1, 0.2], atol=1e-6)
    arm = [JOINT_NAMES.index(j) for j in ARM_JOINTS[:7]]
    np.testing.assert_allclose(env.decoder.target[arm], nominal_pose()[arm] + left, atol=1e-5)
    # out-of-range requests saturate at the decoder's limits, never extrapolate
    big = decode_command(encode_command(base_velocity=(5.0, 0, 0)))
    assert big["base_velocity"][0] == pytest.approx(BASE_SCALE[0], abs=1e-4)
    # like SONIC's latent, a command is spread over the whole token, not one dimension
    walk = encode_command(base_velocity=(0.3, 0, 0))
    assert (np.abs(walk) > 1e-3).sum() > 48
    # directions outside the read-out change nothing
    null = np.linalg.svd(READOUT)[2][COMMAND_DIM:]  # (44, 64) orthogonal complement
    nudged = walk + 0.05 * null[0] / np.abs(null[0]).max()
    np.testing.assert_allclose(decode_command(nudged)["base_velocity"], [0.3, 0, 0], atol=1e-6)
    with pytest.raises(ValueError, match="shape"):
        env.decoder.command(np.zeros(20), env.data)
    with pytest.raises(ValueError, match="non-finite"):
        env.decoder.command(np.full(TOKEN_DIM, np.nan), env.data)


def _random_token_run(amplitude: float, seconds: float, push: float):
    env = G1SkinEnv(OpenFloor(), SimSettings(camera=False))
    env.reset(0)
    rng = np.random.default_rng(0)
    torso = env.handles.torso
    token = np.zeros(TOKEN_DIM)
    track_err, peak_qvel = [], 0.0
    for k in range(int(seconds * 50)):
        if k % 50 == 0:  # a new random token every second
            token = rng.uniform(-amplitude, amplitude, TOKEN_DIM)
        on = (k // 100) % 2 == 1  # pushes on the torso, 2 s on / 2 s off
        env.data.xfrc_applied[torso, :3] = [push, push / 2, 0.0] if on else 0.0
        env.step(token)
        q = env.data.qpos[env.handles.qpos]
        peak_qvel = max(peak_qvel, float(np.abs(env.data.qvel).max()))
        if k % 50 > 25:  # settled part of each hold
            track_err.append(np.abs(q[12:] - env.decoder.target[12:]).mean())
    return env, np.asarray(track_err), peak_qvel


def test_decoder_stable_under_random_tokens_and_pushes():
    # full-range tokens, 40 N pushes: arms collide with the torso, nothing may blow up
    env, _, peak = _random_token_run(1.0, 20.0, 40.0)
    d = env.data
    assert np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))
    assert d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number == 0
    assert peak < 60.0, peak  # rad/s or m/s: no explosion
    assert np.abs(env.decoder.base_ref[:2] - env.base_pose()[:2]).max() < 0.05
    # collision-free amplitudes: the PD loop tracks the decoder's targets
    _, err, _ = _random_token_run(0.15, 10.0, 20.0)
    assert np.median(err) < 0.03, np.median(err)


def test_observation_has_the_real_recording_keys():
    env = G1SkinEnv(make_task("backtap"), SimSettings(camera=True, camera_size=(32, 48)))
    obs = env.reset(3)
    layout = jq_garment()
    assert obs["observation.state"].shape == (46,) and obs["observation.state"].dtype == np.float32
    np.testing.assert_allclose(obs["observation.state"][43:], [0, 0, -1], atol=1e-6)
    np.testing.assert_allclose(obs["observation.state"][:29], nominal_pose(), atol=1e-6)
    assert not obs["observation.state"][29:43].any()  # hand placeholders
    for dev in layout.devices:
        frame = obs[f"observation.tactile.{dev.name}"]
        assert frame.shape == (dev.channels,) and frame.dtype == np.uint8
    for view in ("ego_view_left", "ego_view_right"):
        img = obs[f"observation.images.{view}"]
        assert img.shape == (32, 48, 3) and img.dtype == np.uint8 and img.std() > 1
    assert not np.array_equal(obs["observation.images.ego_view_left"],
                              obs["observation.images.ego_view_right"])  # stereo, not a copy
    obs2 = env.step(encode_command())
    assert obs2["timestamp"] == pytest.approx(0.02)
    assert len(env.skin_times) == 3  # 100 Hz skin: reset sample + two per control step
    env.close()


def test_backtap_expert_passes_and_trivial_policies_fail():
    env = G1SkinEnv(make_task("backtap"), SimSettings(camera=False))
    expert = [run_episode(env, ExpertController(), s).result.success for s in range(5)]
    assert all(expert), expert
    for name, ctrl in trivial_controllers().items():
        wins = [run_episode(env, ctrl, s).result.success for s in range(2)]
        assert sum(wins) == 0, (name, wins)


class LateWalker:
    """Walks only 1.5 s after contact: too late for the paper's 1 s criterion."""

    def reset(self, env, seed):
        self.expert = ExpertController()

    def __call__(self, env, obs):
        task = env.task
        lag = 75
        walk = len(task.log_contact) >= lag and task.log_contact[-lag] > 2.0
        return encode_command(base_velocity=(0.3 if walk else 0.0, 0, 0))


def test_backtap_late_reaction_fails_on_contact_window():
    env = G1SkinEnv(make_task("backtap"), SimSettings(camera=False))
    results = [run_episode(env, LateWalker(), s).result for s in range(3)]
    assert not any(r.success for r in results)
    assert all("release@" in r.reason or "contact@" in r.reason for r in results)


def test_backtap_with_no_press_judges_standing_still():
    """A rollout shorter than the first press (a shortened task) has an empty script: standing
    still passes and walking fails, instead of the check raising on the empty schedule."""
    from univlat.sim.tasks.backtap import BackTapWalking

    class ShortBackTap(BackTapWalking):
        duration_s = 3.5  # every first press starts at 1.5-4 s and lasts >= 3 s: none fits

    env = G1SkinEnv(ShortBackTap(), SimSettings(camera=False, skin=False))
    stand = trivial_controllers()["stand"]
    result = run_episode(env, stand, 3).result
    assert env.task.params["windows"] == []
    assert result.success, result.reason
    assert result.metrics["touches"] == 0.0
    walk = run_episode(env, trivial_controllers()["walk"], 3).result
    assert not walk.success and "still_before_contact" in walk.reason


def test_record_writes_a_valid_dataset_and_nothing_on_failure(tmp_path, monkeypatch):
    from univlat.data.lerobot import DatasetError, LeRobotDataset
    from univlat.data.report import validate_dataset
    from univlat.sim.record import RecordSettings, record_dataset

    out = tmp_path / "bt"
    summary = record_dataset(out, RecordSettings(task="backtap", episodes=2, workers=2,
                                                 camera_size=(32, 32), codec="libx264",
                                                 progress=False))
    assert summary["kept"] == 2
    assert validate_dataset(out, jq_garment()) == []
    ds = LeRobotDataset(out)
    arrays = ds.load_episode(0, [*ds.features, "action.motion_token", "state.left_arm"])
    assert arrays["observation.tactile.torso"].dtype == np.uint8
    # GR00T's schema: one `action` column (LeRobot's), the token its named slice
    assert ds.features["action"]["shape"] == [64] and "action.motion_token" not in ds.features
    np.testing.assert_array_equal(arrays["action.motion_token"], arrays["action"])
    np.testing.assert_array_equal(arrays["state.left_arm"], arrays["observation.state"][:, 15:22])
    assert ds.modality["tactile"]["torso"] == {"original_key": "observation.tactile.torso"}
    assert arrays["action.motion_token"].shape == (1500, 64)
    assert arrays["observation.images.ego_view_left"].shape == (1500, 32, 32, 3)
    # the skin stream was resampled onto the 50 Hz grid: the back lights during contact
    back = jq_garment().regions[1]
    counts = arrays["observation.tactile.torso"][:, list(back.channels)].astype(int)
    walking = (arrays["action.motion_token"] @ READOUT.T)[:, 0] > 0.1  # commanded vx
    assert counts[walking].max(axis=1).mean() > counts[~walking].max(axis=1).mean() + 20
    import univlat.sim.record as record

    real = record.episode_arrays

    def failing(*args, **kw):
        return {**real(*args, **kw), "success": False, "reason": "scripted failure"}

    monkeypatch.setattr(record, "episode_arrays", failing)
    with pytest.raises(DatasetError, match="none of"):
        record_dataset(tmp_path / "never", RecordSettings(
            task="backtap", episodes=1, workers=1, max_attempts=1, progress=False,
            camera_size=(16, 16), codec="libx264"))
    assert not (tmp_path / "never").exists()
    assert not list(tmp_path.glob(".tmp-*"))


def test_backtap_logs_the_persons_presses_and_releases():
    env = G1SkinEnv(make_task("backtap"), SimSettings(camera=False))
    env.reset(seed=3)
    windows = env.task.params["windows"]
    assert env.task.events == [e for a, b in windows for e in ((a, "press"), (b, "release"))]
    assert len(env.task.events) >= 2


def test_the_strip_tells_the_episode(tmp_path):
    """Header with the outcome, each tile's time, and the tiles where the skin was touched
    outlined (orange), read back from the PNG."""
    from PIL import Image

    from univlat.sim.evaluate import save_strip, strip_header

    snaps = [np.full((60, 80, 3), 40, np.uint8) for _ in range(3)]
    notes = [{"t": 0.0, "touched": []}, {"t": 3.0, "touched": ["torso"]},
             {"t": 6.0, "touched": []}]
    row = {"seed": 100000, "success": False, "reason": "failed: release@8.7s"}
    header = strip_header("backtap", "runs/bt/checkpoint-0003600", row)
    assert header == ("backtap, episode 100000, checkpoint-0003600: FAILED (failed: "
                      "release@8.7s)")
    img = np.asarray(Image.open(save_strip(snaps, tmp_path / "s.png", notes, header, False)))
    assert img.shape == (60 + 30, 3 * 80, 3)
    orange = np.array([255, 160, 0])
    border = img[30 + 30, 80]  # left edge of the touched tile, mid-height
    assert (border == orange).all() and not (img[30 + 30, 0] == orange).all()
    assert (img[30 + 30, 160] != orange).any()  # the third tile: no touch, no outline
    assert img[:30, :200].max() > 100  # the header's text


def test_the_chunked_expert_decides_once_per_chunk():
    from types import SimpleNamespace

    from univlat.sim.rollout import ChunkedExpertController

    calls = []

    def expert(env):
        calls.append(env.step_index)
        return np.full(64, env.step_index, np.float32)

    env = SimpleNamespace(step_index=0, task=SimpleNamespace(expert=expert))
    ctrl = ChunkedExpertController(execute=4)
    ctrl.reset(env, 0)
    played = []
    for k in range(10):
        env.step_index = k
        played.append(float(ctrl(env, {})[0]))
    assert calls == [0, 4, 8]  # decisions at chunk starts only
    assert played == [0, 0, 0, 0, 4, 4, 4, 4, 8, 8]  # held through each chunk


def test_standby_skin_frames_are_noisy_reads_before_the_clock_and_refused_after():
    env = G1SkinEnv(make_task("backtap"), SimSettings(camera=False))
    env.reset(0)
    frames = env.standby_skin_frames(4)
    assert len(frames) == 4 and set(frames[0]) == {"torso", "left_arm", "right_arm"}
    assert env.step_index == 0 and env.time == 0.0 and len(env.skin_frames) == 1
    torso = np.stack([f["torso"] for f in frames]).astype(np.float32)
    assert torso.std(axis=0).mean() > 0.1  # fresh noise on every read, nothing touching
    with pytest.raises(ValueError, match="n >= 1"):
        env.standby_skin_frames(0)
    env.step(encode_command())
    with pytest.raises(RuntimeError, match="1 control steps"):
        env.standby_skin_frames(2)
    env.close()
