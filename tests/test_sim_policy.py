"""A checkpoint drives the simulator through the robot's interface; evaluation writes its logs."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from conftest import tiny_config

from univlat.data.image_transforms import ViewTransform
from univlat.data.normalize import Normalizer, compute_stats
from univlat.model.inference import ChunkPredictor
from univlat.model.policy import UniVLaTPolicy
from univlat.sim.decoder import encode_command
from univlat.sim.env import G1SkinEnv, SimSettings
from univlat.sim.policy_control import PolicyController
from univlat.sim.tasks import make_task
from univlat.tactile.layout import jq_garment
from univlat.tactile.preprocess import TactilePreprocessor
from univlat.train.checkpoint import save_model_files, write_atomically


def _checkpoint(path, variant: str, with_skin_path: bool = True):
    torch.manual_seed(0)
    cfg = tiny_config(variant)
    model = UniVLaTPolicy(cfg).eval()
    rng = np.random.default_rng(0)
    stats = {"state": compute_stats(rng.normal(size=(50, cfg.state_dim))),
             "action": compute_stats(rng.uniform(-0.3, 0.3, size=(50, cfg.action_dim))),
             "tactile": compute_stats(rng.uniform(0, 1, size=(50, cfg.tactile.feature_dim)))}
    norm = Normalizer(stats)
    if with_skin_path:
        norm.extras["tactile_preprocessor"] = TactilePreprocessor(jq_garment()).to_dict()
    norm.extras["image_transform"] = dataclasses.asdict(ViewTransform(size=32, resize=32,
                                                                      train=False))
    write_atomically(path, lambda d: save_model_files(d, model, norm, inference_only=True))
    return path


@pytest.mark.parametrize("variant", ["univlat", "no_tactile"])
def test_policy_controller_calibrates_then_plays_chunks(tmp_path, variant):
    ckpt = _checkpoint(tmp_path / "ck", variant)
    ctrl = PolicyController(ChunkPredictor.from_checkpoint(ckpt), execute=8)
    env = G1SkinEnv(make_task("backtap"), SimSettings(camera_size=(32, 32)))
    obs = env.reset(0)
    ctrl.reset(env, 0)
    tokens = []
    for _ in range(30):
        token = ctrl(env, obs)
        tokens.append(token)
        obs = env.step(token)
    stand = encode_command()
    for t in tokens[:9]:  # the skin baseline is calibrated while standing
        np.testing.assert_array_equal(t, stand)
    assert all(t.shape == (64,) and np.all(np.isfinite(t)) for t in tokens)
    assert len(ctrl.inference_seconds) == 3  # chunks at steps 9, 17, 25
    assert not np.allclose(tokens[9], stand)  # the policy, not the calibration pose
    assert len(ctrl.history) == 4 and ctrl.history[-1].shape == (144,)
    assert set(ctrl.baseline) == {"torso", "left_arm", "right_arm"}
    env.close()


def test_policy_controller_errors(tmp_path):
    ckpt = _checkpoint(tmp_path / "ck", "univlat", with_skin_path=False)
    predictor = ChunkPredictor.from_checkpoint(ckpt)
    with pytest.raises(ValueError, match="tactile_preprocessor"):
        PolicyController(predictor)
    ckpt2 = _checkpoint(tmp_path / "ck2", "univlat")
    with pytest.raises(ValueError, match="execute"):
        PolicyController(ChunkPredictor.from_checkpoint(ckpt2), execute=0)


def test_evaluate_writes_summary_log_and_strip(tmp_path):
    from univlat.sim.evaluate import EvalSettings, evaluate

    ckpt = _checkpoint(tmp_path / "ck", "univlat")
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
