"""`data validate` and training read the same checks (issue 11, items 11-13): every numeric
feature finite, every camera the size info.json declares, task indices in range, a missing video
a clear error, touch on unwired channels a warning, per-channel video statistics."""

from __future__ import annotations

import json
import logging
import shutil

import numpy as np
import pytest

from univlat.data.lerobot import DatasetError, LeRobotDataset
from univlat.data.lerobot_source import load_episodes
from univlat.data.lerobot_writer import LeRobotWriter
from univlat.data.report import validate_dataset
from univlat.tactile.layout import jq_garment
from univlat.tactile.preprocess import TactilePreprocessor

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
pytest.importorskip("av")

T = 20


def _write(root, tactile_dtype: str = "uint8", hw: tuple[int, int] = (32, 32), episodes: int = 2,
           edit=None):
    """A dataset in the keys of a G1 recording; `edit(i, frames)` changes episode i."""
    layout = jq_garment()
    features = {
        "observation.state": {"dtype": "float32", "shape": [46], "names": None},
        "action.motion_token": {"dtype": "float32", "shape": [64], "names": None},
        **{f"observation.tactile.{d.name}": {"dtype": tactile_dtype, "shape": [d.channels],
                                             "names": None} for d in layout.devices},
        **{f"observation.images.ego_view_{s}": {"dtype": "video", "shape": [*hw, 3],
                                                "names": ["height", "width", "channel"]}
           for s in ("left", "right")},
    }
    rng = np.random.default_rng(0)
    w = LeRobotWriter(root, 50, features, codec="libx264")
    for i in range(episodes):
        frames = {"observation.state": rng.normal(size=(T, 46)).astype(np.float32),
                  "action.motion_token": rng.uniform(-0.5, 0.5, (T, 64)).astype(np.float32),
                  **{f"observation.tactile.{d.name}": np.full((T, d.channels), 12, tactile_dtype)
                     for d in layout.devices},
                  **{f"observation.images.ego_view_{s}": rng.integers(0, 255, (T, *hw, 3),
                                                                      dtype=np.uint8)
                     for s in ("left", "right")}}
        if edit is not None:
            edit(i, frames)
        w.add_episode(frames, "walk when touched")
    return w.finalize()


def _train_error(root) -> str:
    with pytest.raises(DatasetError) as err:
        load_episodes([root], TactilePreprocessor(jq_garment()), progress=False)
    return str(err.value)


def test_nan_in_tactile_is_found_by_validate_and_by_train(tmp_path):
    def poison(i, frames):
        if i == 1:
            frames["observation.tactile.left_arm"][7, 33] = np.nan

    root = _write(tmp_path / "ds", tactile_dtype="float32", edit=poison)
    problems = validate_dataset(root, jq_garment())
    expected = (f"{root}: episode 1, key 'observation.tactile.left_arm': non-finite value nan "
                "at frame 7, channel 33")
    assert len(problems) == 1 and problems[0].startswith(expected)
    assert expected in _train_error(root)


def test_a_camera_smaller_than_declared_is_found_by_validate_and_by_train(tmp_path):
    root = _write(tmp_path / "ds", hw=(32, 32))
    info_path = root / "meta/info.json"
    info = json.loads(info_path.read_text())
    info["features"]["observation.images.ego_view_right"]["shape"] = [64, 64, 3]
    info_path.write_text(json.dumps(info))
    problems = validate_dataset(root, jq_garment())
    expected = (f"{root}: episode 0, key 'observation.images.ego_view_right': frames are "
                "32x32x3 (H x W x C), meta/info.json declares 64x64x3")
    assert problems[0] == expected and len(problems) == 2  # both episodes
    assert expected in _train_error(root)


def test_task_index_out_of_range(tmp_path):
    root = _write(tmp_path / "ds")
    path = root / "data/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    task = table.column("task_index").to_numpy().copy()
    task[T + 3] = 5  # episode 1, frame 3
    table = table.set_column(table.column_names.index("task_index"), "task_index",
                             pa.array(task))
    pq.write_table(table, path)
    assert validate_dataset(root, jq_garment()) == [
        f"{root}: episode 1, key 'task_index': 5 at frame 3 is outside the 1 task(s) of "
        "meta/tasks"]


def test_a_missing_video_file_is_a_clear_error_in_validate_and_train(tmp_path):
    root = _write(tmp_path / "ds")
    shutil.rmtree(root / "videos/observation.images.ego_view_left")
    problems = validate_dataset(root, jq_garment())
    assert len(problems) == 2 and all("video file missing" in p for p in problems)
    assert "key 'observation.images.ego_view_left'" in problems[0]
    message = _train_error(root)
    assert "episode 0, key 'observation.images.ego_view_left'" in message
    assert "file-000.mp4: video file missing" in message


def test_touch_on_unwired_channels_is_a_warning_naming_the_device(tmp_path, caplog):
    layout = jq_garment()
    unwired = sorted(set(range(256)) - set(layout.valid_channels("torso")))
    wired = layout.valid_channels("torso")

    def touch(i, frames):
        frames["observation.tactile.torso"][12:, unwired[:10]] = 90  # contact, unwired
        frames["observation.tactile.torso"][12:, list(wired[:2])] = 80

    root = _write(tmp_path / "ds", edit=touch)
    warnings: list[str] = []
    assert validate_dataset(root, layout, warnings=warnings) == []
    assert warnings == [f"{root}: device 'torso': 160 touch samples on the {len(unwired)} "
                        "channel(s) the layout does not wire (32 on wired channels): that touch "
                        "is dropped; is --layout the garment this dataset was recorded with?"]
    with caplog.at_level(logging.WARNING):
        load_episodes([root], TactilePreprocessor(layout), progress=False)
    assert "device 'torso': 160 touch samples" in caplog.text
    clean = _write(tmp_path / "clean")
    warnings = []
    validate_dataset(clean, layout, warnings=warnings)
    assert warnings == []


def test_video_statistics_are_per_channel_with_frame_counts(tmp_path):
    colour = np.array([50, 128, 210], np.uint8)

    def paint(i, frames):
        frames["observation.images.ego_view_left"][:] = colour

    root = _write(tmp_path / "ds", hw=(32, 32), edit=paint)
    stats = LeRobotDataset(root).stats()["observation.images.ego_view_left"]
    mean = np.asarray(stats["mean"])
    assert mean.shape == (3, 1, 1)
    np.testing.assert_allclose(mean.ravel(), colour / 255.0, atol=0.03)  # lossy codec
    assert np.asarray(stats["std"]).max() < 0.03
    assert stats["count"] == [2 * T]  # frames sampled, not pixels (all 20 of each episode)
    episodes = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    per_episode = np.asarray(episodes[0]["stats/observation.images.ego_view_left/mean"])
    assert per_episode.shape == (3, 1, 1) and episodes[0][
        "stats/observation.images.ego_view_left/count"] == [T]
