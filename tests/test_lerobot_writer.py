"""The v3.0 writer at LeRobot's parity: files split at the size thresholds, per-episode stats in
the episodes parquet (automatic keys included), dataset stats combined as LeRobot 0.6.1 does."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest

from univlat.data.lerobot import LeRobotDataset
from univlat.data.lerobot_stats import StatsAccumulator, aggregate_stats, vector_stats
from univlat.data.lerobot_writer import LeRobotWriter, next_file

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
pytest.importorskip("av")

FEATURES = {
    "observation.state": {"dtype": "float32", "shape": [8], "names": None},
    "action": {"dtype": "float32", "shape": [4], "names": None},
    "observation.images.ego_view_left": {"dtype": "video", "shape": [48, 64, 3],
                                         "names": ["height", "width", "channel"]},
}
LENGTHS = (30, 45, 20, 60, 35, 50)


def _episodes(seed: int = 0) -> list[dict]:
    rng = np.random.default_rng(seed)
    out = []
    for n, T in enumerate(LENGTHS):
        # noise frames compress badly: a few KB each, so a small threshold splits the videos
        frames = rng.integers(0, 256, (T, 48, 64, 3), dtype=np.uint8)
        out.append({"observation.state": rng.normal(n, 1 + n, (T, 8)).astype(np.float32),
                    "action": rng.uniform(-1, 1, (T, 4)).astype(np.float32),
                    "observation.images.ego_view_left": frames})
    return out


@pytest.fixture(scope="module")
def split(tmp_path_factory):
    root = tmp_path_factory.mktemp("w") / "split"
    episodes = _episodes()
    w = LeRobotWriter(root, 50, FEATURES, codec="libx264", data_files_size_in_mb=0.008,
                      video_files_size_in_mb=0.05, chunks_size=2)
    for i, ep in enumerate(episodes):
        w.add_episode(ep, f"task {i % 2}")
    w.finalize()
    return root, episodes


def _episode_rows(root):
    files = sorted((root / "meta/episodes").glob("chunk-*/file-*.parquet"))
    return [r for f in files for r in pq.read_table(f).to_pylist()]


def test_next_file_wraps_at_chunks_size():
    assert next_file(0, 0, 1000) == (0, 1)
    assert next_file(0, 999, 1000) == (1, 0)
    assert next_file(3, 1, 2) == (4, 0)


def test_files_split_at_the_thresholds_and_episodes_point_into_them(split):
    root, _ = split
    info = json.loads((root / "meta/info.json").read_text())
    assert (info["data_files_size_in_mb"], info["video_files_size_in_mb"],
            info["chunks_size"]) == (0.008, 0.05, 2)
    data_files = sorted(root.glob("data/chunk-*/file-*.parquet"))
    video_files = sorted(root.glob("videos/*/chunk-*/file-*.mp4"))
    assert len(data_files) >= 3 and len(video_files) >= 2
    assert (root / "data/chunk-001/file-000.parquet").exists()  # chunks_size 2: a new chunk
    rows = _episode_rows(root)
    assert [r["episode_index"] for r in rows] == list(range(len(LENGTHS)))
    key = "videos/observation.images.ego_view_left"
    for r in rows:
        table = pq.read_table(root / info["data_path"].format(
            chunk_index=r["data/chunk_index"], file_index=r["data/file_index"]))
        ep_rows = np.flatnonzero(np.asarray(table.column("episode_index")) == r["episode_index"])
        assert len(ep_rows) == r["length"]  # the episode is wholly in the file it names
        index = np.asarray(table.column("index"))[ep_rows]
        assert (index[0], index[-1] + 1) == (r["dataset_from_index"], r["dataset_to_index"])
        assert r[f"{key}/to_timestamp"] - r[f"{key}/from_timestamp"] == \
            pytest.approx(r["length"] / 50)
    # a video file's timestamps restart at 0 and run on inside it
    for prev, r in itertools.pairwise(rows):
        same = (prev[f"{key}/chunk_index"], prev[f"{key}/file_index"]) == \
            (r[f"{key}/chunk_index"], r[f"{key}/file_index"])
        assert r[f"{key}/from_timestamp"] == (prev[f"{key}/to_timestamp"] if same else 0.0)
    # no file runs far past its threshold (the rule estimates the next episode's size)
    assert all(f.stat().st_size / 2**20 < 0.008 * 1.5 for f in data_files)
    assert all(f.stat().st_size / 2**20 < 0.05 * 1.5 for f in video_files)


def test_a_split_dataset_reads_back_frame_for_frame(split):
    root, episodes = split
    ds = LeRobotDataset(root)
    assert [e.length for e in ds.episodes] == list(LENGTHS)
    for i, ep in enumerate(episodes):
        got = ds.load_episode(i)
        np.testing.assert_array_equal(got["observation.state"], ep["observation.state"])
        np.testing.assert_array_equal(got["action"], ep["action"])
        video = got["observation.images.ego_view_left"]
        assert video.shape == ep["observation.images.ego_view_left"].shape
        # lossy, but the right frames: each decoded frame is nearest its own source frame
        src = ep["observation.images.ego_view_left"].astype(np.float32)
        dist = np.abs(video.astype(np.float32)[:, None] - src[None]).mean(axis=(2, 3, 4))
        np.testing.assert_array_equal(dist.argmin(1), np.arange(len(src)))


def test_per_episode_stats_cover_every_feature_and_the_automatic_keys(split):
    root, episodes = split
    rows = _episode_rows(root)
    for r, ep in zip(rows, episodes, strict=True):
        state = ep["observation.state"].astype(np.float64)
        np.testing.assert_allclose(r["stats/observation.state/mean"], state.mean(0), rtol=1e-6)
        np.testing.assert_allclose(r["stats/observation.state/std"], state.std(0), rtol=1e-6)
        np.testing.assert_allclose(r["stats/observation.state/q50"], np.median(state, 0),
                                   rtol=1e-6)
        T = r["length"]
        assert r["stats/frame_index/mean"] == pytest.approx([(T - 1) / 2])
        assert r["stats/frame_index/max"] == [T - 1] and r["stats/frame_index/count"] == [T]
        assert r["stats/episode_index/min"] == [r["episode_index"]]
        assert r["stats/index/min"] == [r["dataset_from_index"]]
        assert r["stats/timestamp/max"] == pytest.approx([(T - 1) / 50])
        img_mean = np.asarray(r["stats/observation.images.ego_view_left/mean"])
        assert img_mean.shape == (3, 1, 1) and 0.3 < img_mean.mean() < 0.7  # in [0, 1]


def test_dataset_stats_combine_the_episodes_as_lerobot_does(split):
    root, episodes = split
    stats = json.loads((root / "meta/stats.json").read_text())
    state = np.concatenate([e["observation.state"] for e in episodes]).astype(np.float64)
    # mean, std (pooled variance), min and max are exact over all frames
    np.testing.assert_allclose(stats["observation.state"]["mean"], state.mean(0), rtol=1e-9)
    np.testing.assert_allclose(stats["observation.state"]["std"], state.std(0), rtol=1e-9)
    np.testing.assert_allclose(stats["observation.state"]["min"], state.min(0))
    assert stats["observation.state"]["count"] == [len(state)]
    # quantiles: the count-weighted mean of the episodes' quantiles (not the global quantile)
    per_ep = np.stack([np.quantile(e["observation.state"].astype(np.float64), 0.9, axis=0)
                       for e in episodes])
    w = np.asarray(LENGTHS, np.float64)[:, None]
    np.testing.assert_allclose(stats["observation.state"]["q90"],
                               (per_ep * w).sum(0) / w.sum(), rtol=1e-9)
    assert not np.allclose(stats["observation.state"]["q90"], np.quantile(state, 0.9, axis=0))
    assert stats["index"]["max"] == [sum(LENGTHS) - 1]
    assert stats["task_index"]["mean"] == pytest.approx([sum(LENGTHS[1::2]) / sum(LENGTHS)])
    assert np.asarray(stats["observation.images.ego_view_left"]["std"]).shape == (3, 1, 1)


def test_running_aggregation_equals_the_batch_formula():
    rng = np.random.default_rng(1)
    parts = [vector_stats(rng.normal(i, 2, (n, 3))) for i, n in enumerate((5, 17, 40))]
    acc = StatsAccumulator()
    for p in parts:
        acc.add(p)
    n = np.array([5, 17, 40.0])[:, None]
    mean = (np.array([p["mean"] for p in parts]) * n).sum(0) / n.sum()
    var = ((np.array([p["std"] for p in parts]) ** 2
            + (np.array([p["mean"] for p in parts]) - mean) ** 2) * n).sum(0) / n.sum()
    got = acc.result()
    np.testing.assert_allclose(got["mean"], mean)
    np.testing.assert_allclose(got["std"], np.sqrt(var))
    assert got == aggregate_stats(parts) and got["count"] == [62]
    with pytest.raises(ValueError, match="'mean' has shape"):
        acc.add(vector_stats(rng.normal(size=(4, 2))))


def test_bad_thresholds_are_named(tmp_path):
    from univlat.data.lerobot import DatasetError

    with pytest.raises(DatasetError, match="data_files_size_in_mb: expected a positive number, "
                                           "got 0"):
        LeRobotWriter(tmp_path / "x", 50, FEATURES, data_files_size_in_mb=0)


def test_stats_recompute_rewrites_stats_json_from_the_data(split, tmp_path, capsys):
    import shutil

    from univlat.cli import main

    root, _ = split
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    written = json.loads((root / "meta/stats.json").read_text())
    (copy / "meta/stats.json").write_text("{}")
    assert main(["data", "stats", "--recompute", "--quiet", str(copy)]) == 0
    assert "| observation.state | 8 |" in capsys.readouterr().out
    again = json.loads((copy / "meta/stats.json").read_text())
    assert sorted(again) == sorted(written)
    for key in ("observation.state", "action", "index", "timestamp", "task_index"):
        for stat, value in written[key].items():
            np.testing.assert_allclose(again[key][stat], value, rtol=1e-9, err_msg=f"{key}/{stat}")
    video = "observation.images.ego_view_left"  # from decoded frames: lossy, close
    np.testing.assert_allclose(again[video]["mean"], written[video]["mean"], atol=0.02)
    assert again[video]["count"] == written[video]["count"]
