"""What we write, read by LeRobot's own code (a Python 3.12 environment with LeRobot 0.6.1, made
by `../shared/tools/lerobot-reference-venv`; skipped without one).

LEROBOT_PYTHON names that environment's python (default ~/.cache/lerobot-ref-venv/bin/python).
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

pytestmark = LEROBOT_MARKS

READ_SCRIPT = """
import json, sys
import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset
ds = LeRobotDataset("local/univlat", root=sys.argv[1])
out = {"episodes": ds.num_episodes, "frames": ds.num_frames, "rows": []}
for i in map(int, sys.argv[2:]):
    item = ds[i]
    out["rows"].append({"episode_index": int(item["episode_index"]),
                        "frame_index": int(item["frame_index"]),
                        "state": item["observation.state"].tolist(),
                        "image_shape": list(item["observation.images.ego_view_left"].shape),
                        "image_mean": float(item["observation.images.ego_view_left"].mean())})
print(json.dumps(out))
"""


def _lerobot(args: list[str], cwd: Path, timeout: int = 900) -> subprocess.CompletedProcess:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1",
           "MUJOCO_GL": "egl", "WANDB_MODE": "disabled"}
    env.pop("PYTHONPATH", None)
    return subprocess.run([str(LEROBOT_PYTHON), *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=timeout)


def test_a_dataset_split_across_files_opens_in_lerobots_reader(tmp_path):
    from univlat.data.lerobot_writer import LeRobotWriter

    features = {
        "observation.state": {"dtype": "float32", "shape": [8], "names": None},
        "action": {"dtype": "float32", "shape": [4], "names": None},
        "observation.images.ego_view_left": {"dtype": "video", "shape": [48, 64, 3],
                                             "names": ["height", "width", "channel"]},
    }
    rng = np.random.default_rng(0)
    lengths = (30, 45, 20, 60, 35)
    w = LeRobotWriter(tmp_path / "split", 50, features, codec="libx264",
                      data_files_size_in_mb=0.008, video_files_size_in_mb=0.002, chunks_size=2)
    states, shades = [], []
    for n, T in enumerate(lengths):
        shade = 40 + 40 * n  # each episode its own grey: a frame from the wrong one shows
        frames = np.full((T, 48, 64, 3), shade, np.uint8)
        frames += rng.integers(0, 32, frames.shape, dtype=np.uint8)  # noise: ~KB per frame
        states.append(rng.normal(size=(T, 8)).astype(np.float32))
        shades.append(shade)
        w.add_episode({"observation.state": states[-1], "action": states[-1][:, :4],
                       "observation.images.ego_view_left": frames}, f"task {n}")
    root = w.finalize()
    assert len(list(root.glob("data/chunk-*/file-*.parquet"))) >= 3
    assert len(list(root.glob("videos/*/chunk-*/file-*.mp4"))) >= 2
    starts = np.cumsum((0, *lengths))
    picks = [int(s + o) for s, T in zip(starts, lengths, strict=False) for o in (0, T - 1)]
    result = _lerobot(["-c", READ_SCRIPT, str(root), *map(str, picks)], tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    out = json.loads(result.stdout.strip().splitlines()[-1])
    assert (out["episodes"], out["frames"]) == (len(lengths), sum(lengths))
    for pick, row in zip(picks, out["rows"], strict=True):
        ep = int(np.searchsorted(starts, pick, side="right") - 1)
        assert row["episode_index"] == ep
        np.testing.assert_allclose(row["state"], states[ep][pick - starts[ep]], rtol=1e-6)
        assert row["image_shape"] == [3, 48, 64]  # LeRobot's CHW float in [0, 1]
        assert abs(row["image_mean"] * 255 - (shades[ep] + 15.5)) < 8


def test_lerobot_train_runs_act_on_a_sim_recorded_dataset(tmp_path):
    data = tmp_path / "backtap"
    subprocess.run([sys.executable, "-m", "univlat.cli", "sim", "record", "--task", "backtap",
                    "--episodes", "2", "--workers", "1", "--codec", "libx264", "--out",
                    str(data), "--quiet"], check=True, env={**os.environ, "MUJOCO_GL": "egl"},
                   timeout=600)
    bin_dir = LEROBOT_PYTHON.parent
    result = _lerobot([str(bin_dir / "lerobot-train"), "--policy.type=act",
                       "--policy.pretrained_backbone_weights=null", "--policy.device=cpu",
                       "--policy.push_to_hub=false", "--policy.chunk_size=10",
                       "--policy.n_action_steps=10", f"--dataset.root={data}",
                       "--dataset.repo_id=local/backtap", "--batch_size=2", "--steps=3",
                       "--num_workers=0", "--log_freq=1", "--save_checkpoint=false",
                       "--wandb.enable=false", f"--output_dir={tmp_path / 'act'}"], tmp_path)
    log = result.stdout + result.stderr
    assert result.returncode == 0, log[-4000:]
    assert "step:3" in log.replace(" ", "") or "step:3" in log, log[-2000:]
