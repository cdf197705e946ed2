"""A checkpoint drives the simulator through the robot's interface; evaluation writes its logs."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import write_tiny_checkpoint

from univlat.model.inference import ChunkPredictor
from univlat.sim.decoder import encode_command
from univlat.sim.env import G1SkinEnv, SimSettings
from univlat.sim.policy_control import PolicyController
from univlat.sim.tasks import make_task


@pytest.mark.parametrize("variant", ["univlat", "no_tactile"])
def test_policy_controller_calibrates_before_the_clock_then_plays_chunks(tmp_path, variant):
    ckpt = write_tiny_checkpoint(tmp_path / "ck", variant)
    ctrl = PolicyController(ChunkPredictor.from_checkpoint(ckpt), execute=8)
    env = G1SkinEnv(make_task("backtap"), SimSettings(camera_size=(32, 32)))
    obs = env.reset(0)
    ctrl.reset(env, 0)
    # the calibration's standby is not part of the episode: its clock and stream are untouched
    assert env.step_index == 0 and env.time == 0.0 and len(env.skin_frames) == 1
    tokens = []
    for _ in range(30):
        token = ctrl(env, obs)
        tokens.append(token)
        obs = env.step(token)
    assert all(t.shape == (64,) and np.all(np.isfinite(t)) for t in tokens)
    assert len(ctrl.inference_seconds) == 4  # chunks at steps 0, 8, 16, 24: no standing first
    assert not np.allclose(tokens[0], encode_command())  # the policy acts from the first step
    if variant == "univlat":
        assert len(ctrl.history) == 4 and ctrl.history[-1].shape == (144,)
        assert set(ctrl.baseline) == {"torso", "left_arm", "right_arm"}
    else:
        assert ctrl.baseline is None  # no skin pathway, nothing calibrated
    env.close()


def test_policy_controller_baseline_is_the_mean_of_the_standby_frames(tmp_path):
    ckpt = write_tiny_checkpoint(tmp_path / "ck", "univlat")
    ctrl = PolicyController(ChunkPredictor.from_checkpoint(ckpt), execute=8,
                            calibration_steps=5)
    env = G1SkinEnv(make_task("backtap"), SimSettings(camera=False))
    env.reset(3)
    ctrl.reset(env, 3)
    twin = G1SkinEnv(make_task("backtap"), SimSettings(camera=False))
    twin.reset(3)  # the same episode: the same baseline offsets and noise stream
    frames = twin.standby_skin_frames(5)
    for dev in ("torso", "left_arm", "right_arm"):
        expected = np.mean([f[dev].astype(np.float64) for f in frames], axis=0)
        np.testing.assert_allclose(ctrl.baseline[dev], expected, rtol=0, atol=1e-4)
        # averaging 5 noisy reads: not any single one of them
        assert not np.array_equal(ctrl.baseline[dev], frames[0][dev].astype(np.float32))


def test_policy_controller_errors(tmp_path):
    ckpt = write_tiny_checkpoint(tmp_path / "ck", "univlat", with_skin_path=False)
    predictor = ChunkPredictor.from_checkpoint(ckpt)
    with pytest.raises(ValueError, match="tactile_preprocessor"):
        PolicyController(predictor)
    ckpt2 = write_tiny_checkpoint(tmp_path / "ck2", "univlat")
    with pytest.raises(ValueError, match="execute"):
        PolicyController(ChunkPredictor.from_checkpoint(ckpt2), execute=0)


def test_evaluate_writes_summary_log_and_strip(tmp_path):
    from univlat.sim.evaluate import EvalSettings, evaluate

    ckpt = write_tiny_checkpoint(tmp_path / "ck", "univlat")
    out = tmp_path / "eval"
    summary = evaluate(str(ckpt), out, EvalSettings(task="backtap", episodes=2, workers=2,
                                                    camera_size=(32, 32), progress=False))
    assert summary["episodes"] == 2 and 0.0 <= summary["success_rate"] <= 1.0
    rows = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert [r["seed"] for r in rows] == [100_000, 100_001]
    assert all("reason" in r and r["inference_ms_mean"] > 0 for r in rows)
    assert (out / "strip.png").stat().st_size > 1000
    assert json.loads((out / "summary.json").read_text())["policy"] == str(ckpt)
    with pytest.raises(FileNotFoundError, match="expert"):
        evaluate(str(tmp_path / "missing"), out, EvalSettings(episodes=1))


def test_evaluate_explicit_seeds_callback_traces_and_validity_counts(tmp_path):
    from univlat.data.rollout_trace import read_rollout
    from univlat.sim.evaluate import EvalSettings, evaluate

    ckpt = write_tiny_checkpoint(tmp_path / "ck", "univlat")
    seen: list[dict] = []
    summary = evaluate(str(ckpt), tmp_path / "eval",
                       EvalSettings(task="basket", seeds=(100_007, 100_003), workers=2,
                                    camera_size=(32, 32), progress=False, traces=True),
                       on_episode=seen.append)
    assert sorted(r["seed"] for r in seen) == [100_003, 100_007]
    assert summary["episodes"] == 2 and summary["chunks"] >= 2
    assert summary["chunks_rejected"] == sum(r["chunks_rejected"] for r in seen)
    for row in seen:
        assert row["chunks"] >= 1 and 0 <= row["chunks_rejected"] <= row["chunks"]
        rec = read_rollout(row["trace"])
        assert set(rec.frames) == {"torso", "left_arm", "right_arm"}
        assert rec.frames["right_arm"].shape == (len(rec.time), 256)
        assert np.all(np.diff(rec.time) > 0) and len(rec.time) >= 2 * row["steps"]
        assert [list(e) for e in rec.events] == row.get("events", [])


def test_policy_controller_rejects_invalid_chunks_and_keeps_playing(tmp_path):
    ckpt = write_tiny_checkpoint(tmp_path / "ck", "no_tactile")
    predictor = ChunkPredictor.from_checkpoint(ckpt)
    chunks = iter([np.full((40, 64), 0.1, np.float32), np.full((40, 64), np.nan, np.float32),
                   np.full((40, 64), 0.2, np.float32)])
    predictor.predict = lambda obs, generator=None: next(chunks)[None]
    ctrl = PolicyController(predictor, execute=4)
    env = G1SkinEnv(make_task("backtap"), SimSettings(camera_size=(32, 32)))
    obs = env.reset(0)
    ctrl.reset(env, 0)
    tokens = []
    for _ in range(12):
        tokens.append(float(ctrl(env, obs)[0]))
        obs = env.step(np.zeros(64, np.float32))
    env.close()
    # chunk 1 from the first step for 4 steps; the NaN chunk is rejected, so chunk 1 goes on
    # for 4 more; then chunk 3
    assert tokens == pytest.approx([0.1] * 8 + [0.2] * 4)
    assert ctrl.chunks == 3 and ctrl.chunks_rejected == 1
