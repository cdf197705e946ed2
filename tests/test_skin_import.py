"""`data add-skin`: a 100 Hz skin stream recorded apart, aligned onto a 50 Hz dataset by the
latest sample, with gaps and late samples reported and the videos left as they were."""

from __future__ import annotations

import json

import numpy as np
import pytest

from univlat.data.lerobot import DatasetError, LeRobotDataset
from univlat.data.skin_import import add_skin, align

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
pytest.importorskip("av")

LENGTHS = (20, 30)


def _dataset(root):
    from univlat.data.lerobot_writer import LeRobotWriter

    w = LeRobotWriter(root, 50, {
        "observation.state": {"dtype": "float32", "shape": [3], "names": None},
        "action": {"dtype": "float32", "shape": [2], "names": None},
        "observation.images.ego_view_left": {"dtype": "video", "shape": [32, 32, 3],
                                             "names": ["height", "width", "channel"]}},
        codec="libx264", modality={"action": {"motion_token": {"start": 0, "end": 2}}})
    rng = np.random.default_rng(0)
    for T in LENGTHS:
        w.add_episode({"observation.state": rng.normal(size=(T, 3)).astype(np.float32),
                       "action": np.zeros((T, 2), np.float32),
                       "observation.images.ego_view_left":
                           rng.integers(0, 255, (T, 32, 32, 3), dtype=np.uint8)}, "tap")
    return w.finalize()


def _stream(path, drop_episode1=()):
    """torso: 4 channels at 100 Hz from -5 ms, the value of channel 0 = sample number; the
    sample numbers in `drop_episode1` are missing from episode 1."""
    rows = {"episode_index": [], "device": [], "timestamp": [], "counts": []}
    for ep, T in enumerate(LENGTHS):
        for n in range(2 * T + 2):
            if ep == 1 and n in drop_episode1:
                continue
            rows["episode_index"].append(ep)
            rows["device"].append("torso")
            rows["timestamp"].append(-0.005 + n * 0.01)
            rows["counts"].append([n % 256, ep, 7, 255])
    pq.write_table(pa.table({"episode_index": pa.array(rows["episode_index"], pa.int64()),
                             "device": rows["device"], "timestamp": rows["timestamp"],
                             "counts": pa.array(rows["counts"], pa.list_(pa.uint8()))}), path)
    return path


def test_latest_sample_alignment_by_hand():
    times = np.array([0.000, 0.010, 0.020, 0.060])  # a 30 ms gap: 3 samples dropped at 100 Hz
    counts = np.arange(4, dtype=np.uint8)[:, None]
    frames = np.array([-0.02, 0.0, 0.02, 0.04, 0.06])
    values, issues = align(times, counts, frames, max_age=0.015, rate_hz=100)
    np.testing.assert_array_equal(values[:, 0], [0, 0, 2, 2, 3])  # before the first: the first
    assert issues == {"dropped": 3, "stale": 1, "missing": 1}  # 0.04 reads a 20 ms old sample


def test_add_skin_writes_the_aligned_counts_and_keeps_the_videos(tmp_path):
    src = _dataset(tmp_path / "src")
    stream = _stream(tmp_path / "skin.parquet", drop_episode1={10, 11, 12})
    report = add_skin(src, stream, tmp_path / "out")
    assert [(r.episode, r.device, r.samples, r.dropped) for r in report] == [
        (0, "torso", 42, 0), (1, "torso", 59, 3)]
    assert report[0].stale == 0 and report[0].missing == 0
    assert report[1].stale == 1  # the frame at 0.12 s reads sample 9 (at 0.085 s), 35 ms old
    out = LeRobotDataset(tmp_path / "out")
    assert out.features["observation.tactile.torso"] == {"dtype": "uint8", "shape": [4],
                                                         "names": None}
    for ep, T in enumerate(LENGTHS):
        got = out.load_episode(ep, ["observation.tactile.torso", "observation.state"])
        # frame k at k/50 s reads sample 2k (at 20k - 5 ms): 5 ms old
        expected = 2 * np.arange(T)
        if ep == 1:
            expected[5:7] = 9  # samples 10-12 are missing: frames 5 and 6 read sample 9
        np.testing.assert_array_equal(got["observation.tactile.torso"][:, 0], expected)
        assert (got["observation.tactile.torso"][:, 1] == ep).all()
        np.testing.assert_array_equal(got["observation.state"],
                                      LeRobotDataset(src).load_episode(ep)["observation.state"])
    for video in src.glob("videos/**/*.mp4"):  # byte for byte
        assert (tmp_path / "out" / video.relative_to(src)).read_bytes() == video.read_bytes()
    stats = out.stats()["observation.tactile.torso"]
    assert stats["max"][3] == 255 and stats["count"] == [sum(LENGTHS)]
    rows = pq.read_table(next((tmp_path / "out/meta/episodes").glob("*/*.parquet"))).to_pylist()
    assert rows[1]["stats/observation.tactile.torso/max"][1] == 1
    modality = json.loads((tmp_path / "out/meta/modality.json").read_text())
    assert modality["tactile"]["torso"] == {"original_key": "observation.tactile.torso"}


def test_bad_streams_are_named(tmp_path):
    from univlat.tactile.layout import jq_garment

    src = _dataset(tmp_path / "src")
    stream = _stream(tmp_path / "skin.parquet")
    with pytest.raises(DatasetError, match="device 'torso': layout 'jq_garment' expects 256 "
                                           "channels, the stream has 4"):
        add_skin(src, stream, tmp_path / "a", layout=jq_garment())
    table = pq.read_table(stream)
    pq.write_table(table.filter(pa.compute.equal(table["episode_index"], 0)),
                   tmp_path / "one.parquet")
    with pytest.raises(DatasetError, match=r"no samples for \(episode, device\) \[\(1, 'torso'\)"):
        add_skin(src, tmp_path / "one.parquet", tmp_path / "b")
    pq.write_table(table.drop_columns(["timestamp"]), tmp_path / "nots.parquet")
    with pytest.raises(DatasetError, match=r"columns \['timestamp'\] missing"):
        add_skin(src, tmp_path / "nots.parquet", tmp_path / "c")
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_the_cli_prints_the_report(tmp_path, capsys):
    from univlat.cli import main

    src = _dataset(tmp_path / "src")
    stream = _stream(tmp_path / "skin.parquet", drop_episode1={4})
    assert main(["data", "add-skin", str(src), str(stream), "--out", str(tmp_path / "o")]) == 0
    out = capsys.readouterr().out
    assert "| 1 | torso | 61 | 1 |" in out and "1 samples dropped" in out
