"""The two LeRobot plugins in LeRobot's own scripts: `lerobot-train --policy.type univlat` on a
small dataset with skin and a tiny GR00T N1.7 base, LeRobot's `act` on the same dataset, and
`lerobot-eval --env.type univlat` for one episode. Runs in a Python 3.12 environment with
LeRobot 0.6.1 (`../shared/tools/lerobot-reference-venv`; LEROBOT_PYTHON names its python),
into which univlat and both plugins are installed (editable, without dependencies); skipped
without one.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import LEROBOT_MARKS, LEROBOT_PYTHON

pytest.importorskip("pyarrow")
pytest.importorskip("av")
pytest.importorskip("transformers")

ROOT = Path(__file__).resolve().parents[1]
pytestmark = LEROBOT_MARKS


def _run(args: list[str], cwd: Path, timeout: int = 900) -> subprocess.CompletedProcess:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1",
           "MUJOCO_GL": "egl", "WANDB_MODE": "disabled"}
    env.pop("PYTHONPATH", None)
    result = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True,
                            timeout=timeout)
    assert result.returncode == 0, (result.stdout + result.stderr)[-5000:]
    return result


def _script(name: str) -> str:
    return str(LEROBOT_PYTHON.parent / name)


@pytest.fixture(scope="module")
def lerobot(tmp_path_factory) -> Path:
    """univlat and both plugins installed into the LeRobot environment."""
    work = tmp_path_factory.mktemp("lerobot")
    probe = subprocess.run([str(LEROBOT_PYTHON), "-c", "import lerobot, mujoco, gymnasium"],
                           capture_output=True, text=True)
    if probe.returncode != 0:
        pytest.skip(f"{LEROBOT_PYTHON}: needs lerobot, mujoco and gymnasium "
                    f"({probe.stderr.strip().splitlines()[-1]})")
    _run([str(LEROBOT_PYTHON), "-m", "pip", "install", "-q", "--no-deps", "-e", str(ROOT),
          "-e", str(ROOT / "plugins/lerobot_policy_univlat"),
          "-e", str(ROOT / "plugins/lerobot_env_univlat")], work)
    return work


@pytest.fixture(scope="module")
def inputs(lerobot) -> dict[str, Path]:
    from univlat.cli import main

    data, base = lerobot / "backtap_skin", lerobot / "tiny_gr00t"
    assert main(["data", "synthetic", str(data), "--episodes", "3", "--frames", "60",
                 "--codec", "libx264"]) == 0
    assert main(["checkpoint", "make-tiny", str(base), "--dtype", "float32"]) == 0
    return {"data": data, "base": base}


@pytest.fixture(scope="module")
def trained(lerobot, inputs) -> Path:
    out = lerobot / "train_univlat"
    result = _run([_script("lerobot-train"), "--policy.type=univlat",
                   f"--policy.base={inputs['base']}", "--policy.variant=univlat",
                   "--policy.device=cpu", "--policy.push_to_hub=false",
                   f"--dataset.root={inputs['data']}", "--dataset.repo_id=local/backtap_skin",
                   "--dataset.video_backend=pyav", "--batch_size=2", "--steps=2",
                   "--num_workers=0", "--log_freq=1", "--save_freq=2", "--wandb.enable=false",
                   f"--output_dir={out}"], lerobot)
    log = result.stdout + result.stderr
    losses = [float(x.split(":")[1]) for x in log.split() if x.startswith("loss_tactile:")]
    assert len(losses) == 2 and all(np.isfinite(losses)), log[-3000:]
    return out / "checkpoints/last/pretrained_model"


def test_lerobot_train_saves_the_policy_without_its_frozen_vlm(trained, inputs):
    from safetensors import safe_open

    files = {p.name for p in trained.iterdir()}
    assert {"config.json", "model.safetensors", "policy_preprocessor.json",
            "policy_preprocessor_step_2_univlat_skin_baseline.safetensors"} <= files
    assert json.loads((trained / "config.json").read_text())["type"] == "univlat"
    with safe_open(str(trained / "model.safetensors"), "pt") as f:
        keys = set(f.keys())
    assert "region_scale" in keys
    assert any(k.startswith("model.tactile.") for k in keys)
    assert any(k.startswith("model.tactile_aux.") for k in keys)  # the EMA teachers too
    # the frozen VLM (and its buffers) comes from policy.base again; the head is trained
    assert any(k.startswith("model.action_head.") for k in keys)
    assert not any(k.startswith("model.backbone.") for k in keys), sorted(keys)[:5]
    vlm = []
    for shard in inputs["base"].glob("*.safetensors"):
        with safe_open(str(shard), "pt") as f:
            vlm += [k for k in f.keys() if k.startswith("backbone.model.")]  # noqa: SIM118
    assert vlm  # the base does hold a VLM that the saved policy leaves out


def test_lerobots_reader_gives_the_policy_our_loaders_skin_windows(lerobot, trained, inputs):
    """LeRobot's dataset reader (delta timestamps, edge padding, pyav frames) and the saved
    processors, then the adapter: the skin windows equal our own loader's features."""
    from univlat.data.lerobot import LeRobotDataset
    from univlat.data.lerobot_source import DatasetKeys, load_episodes
    from univlat.tactile.layout import jq_garment
    from univlat.tactile.preprocess import TactilePreprocessor

    picks = [0, 1, 30, 59, 60, 178]  # episode edges on both sides, the dataset's last frame
    result = _run([str(LEROBOT_PYTHON), str(ROOT / "tests/lerobot_scripts/plugin_windows.py"),
                   str(trained), str(inputs["data"]), *map(str, picks)], lerobot)
    got = json.loads(result.stdout.strip().splitlines()[-1])
    loader = TactilePreprocessor(jq_garment(), 2.0)
    ours = load_episodes([inputs["data"]], loader, DatasetKeys(action="action"), progress=False)
    np.testing.assert_allclose(got["region_scale"], loader.region_scale, rtol=1e-6)
    lengths = [e.length for e in LeRobotDataset(inputs["data"]).episodes]
    for row, (e, t) in enumerate(zip(got["episode_index"], got["frame_index"], strict=True)):
        T = lengths[e]
        feats = ours[e].tactile
        hist, fut = np.arange(t - 3, t + 1), np.arange(t + 1, t + 5)
        np.testing.assert_allclose(got["tactile"][row], feats[hist.clip(0, T - 1)], atol=1e-5)
        np.testing.assert_allclose(got["tactile_future"][row], feats[fut.clip(0, T - 1)],
                                   atol=1e-5)
        assert got["history_pad"][row] == (hist < 0).tolist()
    assert got["raw_torso_max"] > 1.0  # raw counts: LeRobot's normaliser left the skin alone
    assert got["visual_future_latent"][:2] == [len(picks), 4]
    assert np.isfinite(got["loss"]) and np.isfinite(got["loss_tactile"])


def test_lerobots_act_trains_on_the_same_dataset(lerobot, inputs):
    result = _run([_script("lerobot-train"), "--policy.type=act",
                   "--policy.pretrained_backbone_weights=null", "--policy.device=cpu",
                   "--policy.push_to_hub=false", "--policy.chunk_size=10",
                   "--policy.n_action_steps=10", f"--dataset.root={inputs['data']}",
                   "--dataset.repo_id=local/backtap_skin", "--dataset.video_backend=pyav",
                   "--batch_size=2", "--steps=2", "--num_workers=0", "--log_freq=1",
                   "--save_checkpoint=false", "--wandb.enable=false",
                   f"--output_dir={lerobot / 'train_act'}"], lerobot)
    assert "step:2" in (result.stdout + result.stderr).replace(" ", "")


@pytest.mark.heavy
def test_lerobot_eval_runs_an_episode_of_the_benchmark_with_our_policy(lerobot, trained):
    out = lerobot / "eval_univlat"
    _run([_script("lerobot-eval"), "--env.type=univlat", "--env.task=BackTap-v0",
          f"--policy.path={trained}", "--policy.device=cpu", "--eval.n_episodes=1",
          "--eval.batch_size=1", f"--output_dir={out}"], lerobot, timeout=1200)
    info = json.loads((out / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1
    assert len(info["per_task"][0]["metrics"]["successes"]) == 1
    video = Path(info["overall"]["video_paths"][0])
    assert video.is_file() and video.stat().st_size > 10_000
    import av

    with av.open(str(video)) as container:  # the whole 30 s episode, at the env's 50 fps
        stream = container.streams.video[0]
        assert stream.average_rate == 50 and stream.frames >= 1500


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-v"]))
