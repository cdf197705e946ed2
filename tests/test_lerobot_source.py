from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from univlat.config import JQ_REGION_DIMS
from univlat.data.lerobot_source import load_episodes
from univlat.data.report import dataset_table, episodes_to_lerobot, validate_dataset
from univlat.data.synthetic import make_backtap_episodes
from univlat.tactile.layout import jq_garment
from univlat.tactile.preprocess import TactilePreprocessor

pytest.importorskip("pyarrow")
pytest.importorskip("av")
BACK = slice(JQ_REGION_DIMS[0], JQ_REGION_DIMS[0] + JQ_REGION_DIMS[1])


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("rec") / "backtap"
    episodes = make_backtap_episodes(3, seed=5, frames=120)
    episodes_to_lerobot(episodes, root, jq_garment(), codec="libx264")
    return root, episodes


def test_raw_recording_comes_back_as_the_same_touch(recorded):
    root, originals = recorded
    pre = TactilePreprocessor(jq_garment(), deadband=3.0)
    episodes = load_episodes([root], pre, progress=False)
    assert [len(e) for e in episodes] == [120, 120, 120]
    assert pre.region_scale is not None and pre.region_scale.shape == (8,)
    for got, want in zip(episodes, originals, strict=True):
        assert got.tactile.shape == (120, 144)
        touch = want.extras["touch"]
        back = got.tactile[:, BACK].sum(1)
        assert back[touch].min() > 0 and back[~touch].mean() < 0.05 * back[touch].mean()
        np.testing.assert_array_equal(got.state, want.state)
        np.testing.assert_array_equal(got.action, want.action)
        assert got.images.shape == (120, 2, 64, 64, 3)
        assert got.instruction == want.instruction
        # features recovered up to the fitted region scale: same pattern of contact
        corr = np.corrcoef(got.tactile[:, BACK].ravel(), want.tactile[:, BACK].ravel())[0, 1]
        assert corr > 0.95


def test_info_table_and_validation(recorded, tmp_path):
    root, _ = recorded
    table = dataset_table([root])
    assert "| 3 | 360 | 00:07 |" in table and "**Total** | 3 | 360" in table
    # a dataset known only by its instruction shows it shortened, not a paragraph per row
    row = table.splitlines()[2]
    assert len(row.split("|")[1].strip()) <= 48
    # a simulator recording is named by its task
    import json
    import shutil

    sim = tmp_path / "sim"
    shutil.copytree(root, sim)
    (sim / "meta" / "sim_recording.json").write_text(json.dumps({"task": "backtap"}))
    assert "| Back-Tap Walking | 3 | 360 | 00:07 |" in dataset_table(
        [sim], {"backtap": "Back-Tap Walking"})
    assert validate_dataset(root, jq_garment()) == []
    from univlat.tactile.layout import SkinLayout

    data = jq_garment().to_dict()
    data["devices"][0]["channels"] = 128  # a smaller torso than the recording has
    data["regions"] = [r for r in data["regions"] if r["name"] in
                       ("left_shoulder", "left_arm", "right_arm")]
    problems = validate_dataset(root, SkinLayout.from_dict(data))
    assert problems == [f"{root}: feature 'observation.tactile.torso' has shape [256], "
                        "expected [128]"]
    problems = validate_dataset(tmp_path / "nothing", jq_garment())
    assert problems and "meta/info.json: missing" in problems[0]


def test_cli_trains_on_a_dataset_and_saves_the_tactile_preprocessing(recorded, tmp_path):
    root, _ = recorded
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "univlat.cli", "train", "--data", str(root),
                           "--backbone", "toy", "--steps", "2", "--batch-size", "4", "--quiet",
                           "--no-tensorboard", "--out", str(out)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    norm = json.loads((out / "checkpoint-0000002" / "normalization.json").read_text())
    pre = TactilePreprocessor.from_dict(norm["extras"]["tactile_preprocessor"])
    assert pre.layout == jq_garment() and pre.region_scale is not None
    proc = subprocess.run([sys.executable, "-m", "univlat.cli", "data", "validate", str(root),
                           str(tmp_path / "missing")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1 and "1 problem(s), 0 warning(s) in 2 dataset(s)" in proc.stdout


def test_deployment_path_reproduces_the_training_features(recorded):
    """The robot-side loop gets raw device frames; the saved preprocessing must turn them into
    the very features the policy was trained on."""
    import torch

    from univlat.data.lerobot import LeRobotDataset
    from univlat.tactile.preprocess import estimate_baseline

    root, _ = recorded
    pre = TactilePreprocessor(jq_garment(), deadband=3.0)
    trained = load_episodes([root], pre, progress=False)[1].tactile
    deployed = TactilePreprocessor.from_dict(json.loads(json.dumps(pre.to_dict())))
    raw = LeRobotDataset(root).load_episode(1)
    frames = {d: raw[f"observation.tactile.{d}"] for d in deployed.layout.device_names}
    baseline = {d: estimate_baseline(v, 10) for d, v in frames.items()}  # session start
    live = deployed({d: torch.from_numpy(v[40:44]) for d, v in frames.items()}, baseline)
    np.testing.assert_allclose(live.numpy(), trained[40:44], rtol=1e-6, atol=1e-6)


def test_camera_views_are_taken_by_name_in_the_policys_order(recorded):
    """A GR00T checkpoint names its views (modality config); training must feed the same
    cameras in the same order the server will, whatever order the dataset sorts them in."""
    from univlat.data.lerobot import DatasetError, LeRobotDataset
    from univlat.data.lerobot_source import DatasetKeys, check_dataset

    root, _ = recorded
    pre = TactilePreprocessor(jq_garment())
    sorted_order = load_episodes([root], pre, progress=False)[0].images
    swapped = DatasetKeys(views=("ego_view_right", "ego_view_left"))
    got = load_episodes([root], pre, keys=swapped, fit_region_scale=False,
                        progress=False)[0].images
    np.testing.assert_array_equal(got[:, 0], sorted_order[:, 1])
    np.testing.assert_array_equal(got[:, 1], sorted_order[:, 0])
    wrong = DatasetKeys(views=("ego_view", "wrist_view"))
    problems = check_dataset(LeRobotDataset(root), jq_garment(), wrong)
    assert any("'ego_view'" in p and "observation.images.ego_view_left" in p for p in problems)
    with pytest.raises(DatasetError, match="camera view 'wrist_view' missing"):
        load_episodes([root], pre, keys=wrong, progress=False)


def test_deferred_frames_decode_per_episode_and_the_cache_maps_features(recorded, tmp_path,
                                                                       monkeypatch):
    """The training path holds no video: each episode's frames are decoded only to encode
    them, the features come back memory-mapped, and a cache hit decodes nothing."""
    import pickle

    from univlat.config import make_config
    from univlat.data.lerobot_source import EpisodeFrames
    from univlat.model.backbone import build_backbone
    from univlat.model.visual_cache import cache_visual_features

    root, _ = recorded
    eager = load_episodes([root], TactilePreprocessor(jq_garment()), progress=False)
    lazy = load_episodes([root], TactilePreprocessor(jq_garment()), progress=False,
                         defer_frames=True)
    assert all(e.images is None and e.num_views == 2 for e in lazy)
    handle = pickle.loads(pickle.dumps(lazy[1].frame_source))  # a data-loader worker's copy
    np.testing.assert_array_equal(handle(), eager[1].images)
    np.testing.assert_array_equal(lazy[1].tactile, eager[1].tactile)
    cfg = make_config("tiny", "univlat", **{"backbone.kind": "toy"})
    backbone = build_backbone(cfg.backbone, cfg.head.backbone_embedding_dim)
    cache_visual_features(eager, backbone, progress=False)  # in memory, no cache
    cache_visual_features(lazy, backbone, progress=False, cache_dir=tmp_path)
    for a, b in zip(eager, lazy, strict=True):
        assert isinstance(b.image_features.base, np.memmap) and b.images is None  # mapped
        np.testing.assert_array_equal(np.asarray(b.image_features), a.image_features)
        np.testing.assert_allclose(b.visual_latent, a.visual_latent, rtol=1e-6)

    def no_decoding(self):
        raise AssertionError("a cache hit must not decode video")

    monkeypatch.setattr(EpisodeFrames, "__call__", no_decoding)
    again = load_episodes([root], TactilePreprocessor(jq_garment()), progress=False,
                          defer_frames=True)
    cache_visual_features(again, backbone, progress=False, cache_dir=tmp_path)
    np.testing.assert_array_equal(np.asarray(again[2].image_features), eager[2].image_features)


def _mapped(arr) -> bool:
    while arr is not None:
        if isinstance(arr, np.memmap):
            return True
        arr = arr.base
    return False


def test_column_cache_maps_the_same_columns_and_a_hit_reads_no_data_file(recorded, tmp_path,
                                                                        monkeypatch, caplog):
    """State, actions and skin features come back memory-mapped from one file per episode,
    equal to an in-memory read; a second read with the same settings opens those files (no
    parquet read, the same region scale, the same warnings); a changed setting or data file
    reads the data again."""
    import logging
    import os

    from univlat.data.lerobot import LeRobotDataset

    root, _ = recorded
    held_pre = TactilePreprocessor(jq_garment())
    held = load_episodes([root], held_pre, progress=False, defer_frames=True)
    cache = tmp_path / "columns"
    pre = TactilePreprocessor(jq_garment())
    mapped = load_episodes([root], pre, progress=False, defer_frames=True, column_cache=cache)
    assert len(list(cache.glob("*.npy"))) == 3 and not list(cache.glob("*.tmp*"))
    np.testing.assert_array_equal(pre.region_scale, held_pre.region_scale)
    for a, b in zip(held, mapped, strict=True):
        for key in ("state", "action", "tactile"):
            got = getattr(b, key)
            assert _mapped(got), key  # a view of the mapped file
            np.testing.assert_array_equal(got, getattr(a, key))
        assert b.source == a.source

    def no_reading(self, i, keys=None):
        if any(not k.startswith("observation.images") for k in keys or ["all"]):
            raise AssertionError(f"a column-cache hit read the data file for {keys}")
        return original(self, i, keys)

    original = LeRobotDataset.load_episode
    monkeypatch.setattr(LeRobotDataset, "load_episode", no_reading)
    again_pre = TactilePreprocessor(jq_garment())
    again = load_episodes([root], again_pre, progress=False, defer_frames=True,
                          column_cache=cache)
    np.testing.assert_array_equal(again_pre.region_scale, pre.region_scale)
    np.testing.assert_array_equal(again[2].tactile, held[2].tactile)
    with pytest.raises(AssertionError, match="read the data file"):  # another deadband: a miss
        load_episodes([root], TactilePreprocessor(jq_garment(), deadband=5.0), progress=False,
                      defer_frames=True, column_cache=cache)
    monkeypatch.setattr(LeRobotDataset, "load_episode", original)
    data_file = next(root.glob("data/**/*.parquet"))
    os.utime(data_file, ns=(data_file.stat().st_atime_ns, data_file.stat().st_mtime_ns + 10))
    with caplog.at_level(logging.INFO, logger="univlat.data.lerobot_source"):
        load_episodes([root], TactilePreprocessor(jq_garment()), progress=False,
                      defer_frames=True, column_cache=cache)
    assert "reused" not in caplog.text  # a touched data file: read again
    assert len(list(cache.glob("*.npy"))) == 6


def test_windows_over_mapped_columns_equal_windows_over_held_ones(recorded, tmp_path):
    from univlat.data.normalize import Normalizer
    from univlat.data.windows import WindowDataset

    root, _ = recorded
    held = load_episodes([root], TactilePreprocessor(jq_garment()), progress=False,
                         defer_frames=True)
    mapped = load_episodes([root], TactilePreprocessor(jq_garment()), progress=False,
                           defer_frames=True, column_cache=tmp_path)
    norm = Normalizer.fit(held)
    assert Normalizer.fit(mapped).stats == norm.stats
    a, b = (WindowDataset(e, normalizer=norm) for e in (held, mapped))
    assert len(a) == len(b) == 360 and b.anchor(359) == (2, 119) and b.anchor(120) == (1, 0)
    with pytest.raises(IndexError, match="360 windows"):
        b.anchor(360)
    for i in (0, 119, 120, 245, 359):
        x, y = a[i], b[i]
        for key in ("state", "tactile", "action", "tactile_future", "state_future"):
            assert torch.equal(x[key], y[key]), (i, key)


def test_views_of_two_sizes_are_refused_by_name(recorded, monkeypatch):
    """Training stacks the cameras into one array: a dataset whose right view is smaller than
    its left must say so (episode, each view's size), not fail inside numpy."""
    from univlat.data.lerobot import DatasetError, LeRobotDataset
    from univlat.data.lerobot_source import EpisodeFrames

    root, _ = recorded
    handle = EpisodeFrames(str(root), 1, ("observation.images.ego_view_left",
                                          "observation.images.ego_view_right"))
    real = LeRobotDataset.video_frames

    def right_view_cropped(self, episode, key, start, stop):
        frames = real(self, episode, key, start, stop)
        return frames[:, :-4] if key.endswith("right") else frames

    monkeypatch.setattr(LeRobotDataset, "video_frames", right_view_cropped)
    with pytest.raises(DatasetError, match=r"episode 1: camera views differ in size .*"
                                           r"ego_view_right': \(\d+, \d+, 3\)"):
        handle.segment(0, 5)
    monkeypatch.setattr(LeRobotDataset, "video_frames", real)
    assert handle.segment(0, 5).shape[:2] == (5, 2)  # the same views, one size: stacked


def test_training_on_a_hugging_recording_predicts_the_tasks_chunk(recorded, tmp_path):
    """A simulator recording names its task; `univlat train` on it trains the stand-in at the
    task's own chunk (Hugging's 8 tokens), as `univlat experiment` does, unless told otherwise."""
    import shutil

    root, _ = recorded
    hug = tmp_path / "hugging"
    shutil.copytree(root, hug)
    (hug / "meta" / "sim_recording.json").write_text(json.dumps({"task": "hugging"}))

    def trained_horizon(*extra: str) -> int:
        out = tmp_path / f"run{len(extra)}"
        proc = subprocess.run([sys.executable, "-m", "univlat.cli", "train", "--data", str(hug),
                               "--backbone", "toy", "--steps", "1", "--batch-size", "2",
                               "--quiet", "--no-tensorboard", "--out", str(out), *extra],
                              capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr[-2000:]
        cfg = json.loads((out / "checkpoint-0000001" / "config.json").read_text())
        return cfg["head"]["action_horizon"]

    assert trained_horizon() == 8
    assert trained_horizon("--set", "head.action_horizon=16") == 16


def test_recordings_of_tasks_with_different_chunks_are_refused_together(recorded, tmp_path):
    import shutil

    from univlat.sim.tasks import recorded_chunk_overrides

    root, _ = recorded
    for task in ("hugging", "backtap"):
        shutil.copytree(root, tmp_path / task)
        (tmp_path / task / "meta" / "sim_recording.json").write_text(json.dumps({"task": task}))
    assert recorded_chunk_overrides([root]) == {}  # not a simulator recording
    assert recorded_chunk_overrides([tmp_path / "backtap"]) == {}  # the preset's chunk
    assert recorded_chunk_overrides([tmp_path / "hugging", root]) == {"head.action_horizon": 8}
    refused = r"hugging.*8 tokens.*backtap.*preset.*head\.action_horizon"
    with pytest.raises(ValueError, match=refused):
        recorded_chunk_overrides([tmp_path / "hugging", tmp_path / "backtap"])
