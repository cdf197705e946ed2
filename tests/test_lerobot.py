from __future__ import annotations

import json

import numpy as np
import pytest

from univlat.data.convert import convert_dataset
from univlat.data.lerobot import DatasetError, LeRobotDataset
from univlat.data.lerobot_writer import LeRobotWriter
from univlat.data.synthetic import BackTapTask, make_backtap_episode

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
pytest.importorskip("av")

FEATURES = {
    "observation.state": {"dtype": "float32", "shape": [46], "names": None},
    "action.motion_token": {"dtype": "float32", "shape": [64], "names": None},
    "observation.tactile.torso": {"dtype": "uint8", "shape": [256], "names": None},
    "observation.images.ego_view_left": {"dtype": "video", "shape": [64, 64, 3],
                                         "names": ["height", "width", "channel"]},
}


def _episodes(n: int, T: int = 30, seed: int = 0) -> list[dict]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        ep = make_backtap_episode(rng, BackTapTask(), frames=T)
        out.append({"observation.state": ep.state, "action.motion_token": ep.action,
                    "observation.tactile.torso": rng.integers(0, 256, (T, 256)).astype(np.uint8),
                    "observation.images.ego_view_left": ep.images[:, 0]})
    return out


def _write(root, episodes, codec="libx264"):
    w = LeRobotWriter(root, fps=50, features=FEATURES, codec=codec)
    for i, ep in enumerate(episodes):
        w.add_episode(ep, task=f"task {i % 2}")
    return w.finalize()


def test_v3_write_read_round_trip(tmp_path):
    episodes = _episodes(3, T=30)
    _write(tmp_path / "ds", episodes)
    ds = LeRobotDataset(tmp_path / "ds")
    assert ds.version == "v3.0" and ds.fps == 50 and len(ds.episodes) == 3
    assert ds.tasks == ["task 0", "task 1"]
    info = json.loads((tmp_path / "ds/meta/info.json").read_text())
    assert info["total_frames"] == 90 and info["features"]["index"]["dtype"] == "int64"
    for i, ep in enumerate(episodes):
        got = ds.load_episode(i)
        for key in ("observation.state", "action.motion_token", "observation.tactile.torso"):
            np.testing.assert_array_equal(got[key], ep[key])
            assert got[key].dtype == ep[key].dtype
        video = got["observation.images.ego_view_left"]
        assert video.shape == (30, 64, 64, 3)
        err = np.abs(video.astype(float) - ep["observation.images.ego_view_left"]).mean()
        assert err < 6.0  # lossy codec, a few grey levels
        np.testing.assert_array_equal(got["frame_index"], np.arange(30))
    tasks = pq.read_table(tmp_path / "ds/meta/tasks.parquet")
    assert tasks.column("task").to_pylist() == ["task 0", "task 1"]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    stats = ds.stats()
    for key in ("min", "max", "mean", "std", "count", "q01", "q99"):
        assert key in stats["observation.state"]
    assert np.asarray(stats["observation.images.ego_view_left"]["mean"]).shape == (3, 1, 1)
    all_state = np.concatenate([e["observation.state"] for e in episodes])
    np.testing.assert_allclose(stats["observation.state"]["max"], all_state.max(0), rtol=1e-6)


def _write_v21(root, episodes):
    """A v2.1 dataset as LeRobot <= 0.3 (and the SONIC recorder) lays it out."""
    from univlat.data.video import encode_video

    (root / "meta").mkdir(parents=True)
    lines, index = [], 0
    for i, ep in enumerate(episodes):
        T = len(ep["observation.state"])
        table = {k: pa.array(list(v)) for k, v in ep.items() if FEATURES[k]["dtype"] != "video"}
        table.update(timestamp=pa.array(np.arange(T, dtype=np.float32) / 50),
                     frame_index=pa.array(np.arange(T)), episode_index=pa.array([i] * T),
                     index=pa.array(np.arange(index, index + T)), task_index=pa.array([0] * T))
        (root / "data/chunk-000").mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(table), root / f"data/chunk-000/episode_{i:06d}.parquet")
        encode_video(root / f"videos/chunk-000/observation.images.ego_view_left/"
                     f"episode_{i:06d}.mp4", ep["observation.images.ego_view_left"], 50, "libx264")
        lines.append(json.dumps({"episode_index": i, "tasks": ["walk"], "length": T}))
        index += T
    (root / "meta/episodes.jsonl").write_text("\n".join(lines) + "\n")
    (root / "meta/tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": "walk"}) + "\n")
    info = {"codebase_version": "v2.1", "fps": 50, "features": FEATURES, "chunks_size": 1000,
            "total_episodes": len(episodes), "robot_type": "g1",
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/"
                          "episode_{episode_index:06d}.mp4"}
    (root / "meta/info.json").write_text(json.dumps(info))


def test_v21_read_and_convert_to_v3(tmp_path):
    episodes = _episodes(2, T=25, seed=1)
    _write_v21(tmp_path / "old", episodes)
    old = LeRobotDataset(tmp_path / "old")
    assert old.version == "v2.1"
    np.testing.assert_array_equal(old.load_episode(1)["observation.tactile.torso"],
                                  episodes[1]["observation.tactile.torso"])
    convert_dataset(tmp_path / "old", tmp_path / "new", codec="libx264")
    new = LeRobotDataset(tmp_path / "new")
    assert new.version == "v3.0" and [e.length for e in new.episodes] == [25, 25]
    for i in range(2):
        got = new.load_episode(i, ["observation.state", "action", "action.motion_token"])
        np.testing.assert_array_equal(got["observation.state"], episodes[i]["observation.state"])
        # the old column is the new `action`, and still readable under its old name
        np.testing.assert_array_equal(got["action"], episodes[i]["action.motion_token"])
        np.testing.assert_array_equal(got["action.motion_token"], got["action"])


def test_damaged_datasets_give_clear_errors(tmp_path):
    _write(tmp_path / "ds", _episodes(2, T=20))
    data = tmp_path / "ds/data/chunk-000/file-000.parquet"
    raw = data.read_bytes()
    data.write_bytes(raw[: len(raw) // 2])  # truncated
    with pytest.raises(DatasetError, match=r"file-000\.parquet: cannot read parquet"):
        LeRobotDataset(tmp_path / "ds").load_episode(0)
    data.write_bytes(raw)
    video = tmp_path / "ds/videos/observation.images.ego_view_left/chunk-000/file-000.mp4"
    vraw = video.read_bytes()
    video.write_bytes(vraw[: len(vraw) // 3])
    with pytest.raises(Exception, match=r"file-000\.mp4"):
        LeRobotDataset(tmp_path / "ds").load_episode(1)
    ds = LeRobotDataset(tmp_path / "ds")
    with pytest.raises(DatasetError, match=r"unknown keys \['observation.tactile.left_arm'\]"):
        ds.load_episode(0, ["observation.tactile.left_arm"])
    info = json.loads((tmp_path / "ds/meta/info.json").read_text())
    info["features"]["observation.state"]["shape"] = [45]
    (tmp_path / "ds/meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetError, match=r"'observation.state': expected shape \(20, 45\)"):
        LeRobotDataset(tmp_path / "ds").load_episode(0, ["observation.state"])
    info["codebase_version"] = "v2.0"
    (tmp_path / "ds/meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetError, match=r"codebase_version expected 'v2\.1' or 'v3\.0'"):
        LeRobotDataset(tmp_path / "ds")


def test_writer_refuses_bad_episodes_and_never_leaves_half_a_dataset(tmp_path):
    w = LeRobotWriter(tmp_path / "ds", 50, FEATURES, codec="libx264")
    ep = _episodes(1, T=10)[0]
    with pytest.raises(DatasetError, match=r"missing keys \['action.motion_token'\]"):
        w.add_episode({k: v for k, v in ep.items() if k != "action.motion_token"}, "t")
    bad = dict(ep, **{"observation.state": np.zeros((10, 45), np.float32)})
    with pytest.raises(DatasetError, match=r"'observation.state': expected shape \(10, 46\)"):
        w.add_episode(bad, "t")
    w.add_episode(ep, "t")
    assert not (tmp_path / "ds").exists()  # nothing visible until finalize
    w.abort()
    assert not list(tmp_path.iterdir())
    _write(tmp_path / "ds", [ep])
    with pytest.raises(FileExistsError):
        LeRobotWriter(tmp_path / "ds", 50, FEATURES)


def test_image_features_stored_in_parquet_are_decoded(tmp_path):
    import io

    from PIL import Image

    episodes = _episodes(1, T=6, seed=3)
    _write_v21(tmp_path / "old", episodes)
    frames = episodes[0]["observation.images.ego_view_left"]
    blobs = []
    for f in frames:
        buf = io.BytesIO()
        Image.fromarray(f).save(buf, format="PNG")
        blobs.append({"bytes": buf.getvalue(), "path": None})
    path = tmp_path / "old/data/chunk-000/episode_000000.parquet"
    table = pq.read_table(path).append_column("observation.images.wrist", pa.array(blobs))
    pq.write_table(table, path)
    info = json.loads((tmp_path / "old/meta/info.json").read_text())
    info["features"]["observation.images.wrist"] = {"dtype": "image", "shape": [64, 64, 3]}
    (tmp_path / "old/meta/info.json").write_text(json.dumps(info))
    got = LeRobotDataset(tmp_path / "old").load_episode(0, ["observation.images.wrist"])
    np.testing.assert_array_equal(got["observation.images.wrist"], frames)  # PNG is lossless
