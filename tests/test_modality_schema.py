"""GR00T's LeRobot schema: one `action` column (what LeRobot's policies read) whose parts
meta/modality.json names, read alike with the older separate-column layout."""

from __future__ import annotations

import json

import numpy as np
import pytest

from univlat.data.convert import convert_dataset
from univlat.data.lerobot import DatasetError, LeRobotDataset
from univlat.data.lerobot_source import load_episodes
from univlat.data.lerobot_writer import LeRobotWriter
from univlat.data.report import episodes_to_lerobot
from univlat.data.synthetic import make_backtap_episodes
from univlat.tactile.layout import jq_garment
from univlat.tactile.preprocess import TactilePreprocessor

pytest.importorskip("pyarrow")
pytest.importorskip("av")


def policy_feature_types(features: dict[str, dict]) -> dict[str, tuple[str, tuple]]:
    """How LeRobot 0.6's policy factory types dataset features (`dataset_to_policy_features`):
    cameras VISUAL (channel-first), `observation.environment_state` ENV, any other
    `observation.*` STATE, `action*` ACTION, the rest ignored. A policy then takes its action
    from the feature named exactly `action`."""
    out = {}
    for key, ft in features.items():
        shape = tuple(ft["shape"])
        if ft["dtype"] in ("image", "video"):
            if ft["names"][2] in ("channel", "channels"):
                shape = (shape[2], shape[0], shape[1])
            out[key] = ("VISUAL", shape)
        elif key == "observation.environment_state":
            out[key] = ("ENV", shape)
        elif key.startswith("observation"):
            out[key] = ("STATE", shape)
        elif key.startswith("action"):
            out[key] = ("ACTION", shape)
    return out


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    root = tmp_path_factory.mktemp("schema") / "bt"
    episodes = make_backtap_episodes(2, seed=3, frames=40)
    return episodes_to_lerobot(episodes, root, jq_garment(), codec="libx264"), episodes


def test_a_written_dataset_types_as_lerobot_policies_expect(written):
    root, _ = written
    ds = LeRobotDataset(root)
    types = policy_feature_types(ds.features)
    actions = {k: v for k, v in types.items() if v[0] == "ACTION"}
    assert actions == {"action": ("ACTION", (64,))}  # the one key `config.action_feature` reads
    assert types["observation.state"] == ("STATE", (46,))
    assert types["observation.images.ego_view_left"] == ("VISUAL", (3, 64, 64))
    assert types["observation.images.ego_view_right"][0] == "VISUAL"
    for device in jq_garment().devices:
        assert types[f"observation.tactile.{device.name}"] == ("STATE", (device.channels,))
    stats = ds.stats()
    assert "action" in stats and "action.motion_token" not in stats


def test_modality_json_slices_the_columns_as_gr00t_reads_them(written):
    root, episodes = written
    modality = json.loads((root / "meta/modality.json").read_text())
    assert modality["action"] == {"motion_token": {"start": 0, "end": 64}}
    assert modality["state"]["left_leg"] == {"start": 0, "end": 6}
    assert modality["state"]["right_arm"] == {"start": 22, "end": 29}
    assert modality["state"]["projected_gravity"] == {"start": 43, "end": 46}
    assert modality["video"]["ego_view_left"] == {
        "original_key": "observation.images.ego_view_left"}
    assert set(modality["tactile"]) == set(jq_garment().device_names)
    assert modality["annotation"] == {"human.task_description": {"original_key": "task_index"}}
    ds = LeRobotDataset(root)
    got = ds.load_episode(1, ["action.motion_token", "state.waist", "observation.state"])
    np.testing.assert_array_equal(got["action.motion_token"], episodes[1].action)
    np.testing.assert_array_equal(got["state.waist"], got["observation.state"][:, 12:15])
    assert ds.feature("state.waist")["shape"] == [3]
    with pytest.raises(DatasetError, match=r"unknown keys \['action.left_hand'\].*modality keys"):
        ds.load_episode(0, ["action.left_hand"])


def test_both_layouts_train_on_the_same_episodes(written, tmp_path):
    """Our older layout (a separate `action.motion_token` column, no modality.json) and
    GR00T's give the training path the same arrays."""
    root, _ = written
    old = tmp_path / "old"
    ds = LeRobotDataset(root)
    features = {("action.motion_token" if k == "action" else k): {kk: vv for kk, vv in f.items()
                                                                 if kk != "info"}
                for k, f in ds.features.items() if k not in ("timestamp", "frame_index",
                                                              "episode_index", "index",
                                                              "task_index")}
    w = LeRobotWriter(old, ds.fps, features, codec="libx264")
    for i, ep in enumerate(ds.episodes):
        arrays = ds.load_episode(i, [k for k in ds.features if k in features or k == "action"])
        arrays["action.motion_token"] = arrays.pop("action")
        w.add_episode(arrays, ep.tasks[0])
    w.finalize()
    assert LeRobotDataset(old).modality == {}
    pre = TactilePreprocessor(jq_garment())
    a = load_episodes([root], pre, progress=False)
    b = load_episodes([old], TactilePreprocessor(jq_garment()), progress=False)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.action, y.action)
        np.testing.assert_array_equal(x.tactile, y.tactile)
    # and `data convert` turns the old layout into the new one
    new = convert_dataset(old, tmp_path / "new", codec="libx264")
    assert json.loads((new / "meta/modality.json").read_text())["action"] == \
        {"motion_token": {"start": 0, "end": 64}}
    c = load_episodes([new], TactilePreprocessor(jq_garment()), progress=False)
    np.testing.assert_array_equal(c[1].action, a[1].action)


def test_convert_joins_separate_action_parts_in_declared_order(tmp_path):
    T = 12
    rng = np.random.default_rng(0)
    features = {"observation.state": {"dtype": "float32", "shape": [5], "names": None},
                "action.motion_token": {"dtype": "float32", "shape": [4], "names": None},
                "action.left_hand": {"dtype": "float32", "shape": [3], "names": None}}
    w = LeRobotWriter(tmp_path / "split", 50, features)
    parts = {k: rng.normal(size=(T, f["shape"][0])).astype(np.float32)
             for k, f in features.items()}
    w.add_episode(parts, "reach")
    w.finalize()
    out = convert_dataset(tmp_path / "split", tmp_path / "joined", codec="libx264")
    ds = LeRobotDataset(out)
    assert ds.features["action"]["shape"] == [7] and "action.left_hand" not in ds.features
    assert ds.modality["action"] == {"motion_token": {"start": 0, "end": 4},
                                     "left_hand": {"start": 4, "end": 7}}
    assert "state" not in ds.modality  # 5 dims: not the G1's groups, so none are guessed
    got = ds.load_episode(0, ["action", "action.left_hand", "action.motion_token"])
    np.testing.assert_array_equal(got["action"], np.concatenate(
        [parts["action.motion_token"], parts["action.left_hand"]], axis=1))
    np.testing.assert_array_equal(got["action.left_hand"], parts["action.left_hand"])


def test_a_modality_file_that_disagrees_with_the_features_is_named(written, tmp_path):
    import shutil

    root, _ = written
    bad = tmp_path / "bad"
    shutil.copytree(root, bad)
    modality = json.loads((bad / "meta/modality.json").read_text())
    modality["action"]["motion_token"]["end"] = 70
    (bad / "meta/modality.json").write_text(json.dumps(modality))
    with pytest.raises(DatasetError, match=r"action.motion_token: expected 0 <= start < end "
                                           r"<= 64 .*got start=0, end=70"):
        LeRobotDataset(bad)
    modality["action"]["motion_token"]["end"] = 64
    modality["tactile"]["torso"] = {"original_key": "observation.tactile.chest"}
    (bad / "meta/modality.json").write_text(json.dumps(modality))
    with pytest.raises(DatasetError, match=r"tactile.torso: original_key "
                                           r"'observation.tactile.chest' is not a feature"):
        LeRobotDataset(bad)
    with pytest.raises(DatasetError, match="'action' slices need the feature 'action'"):
        LeRobotWriter(tmp_path / "w", 50, {"observation.state": {
            "dtype": "float32", "shape": [2], "names": None}},
            modality={"action": {"motion_token": {"start": 0, "end": 2}}})
    assert not (tmp_path / "w").exists()


def test_a_plain_lerobot_action_without_modality_reads_as_the_motion_tokens(tmp_path):
    from univlat.data.lerobot_writer import LeRobotWriter

    w = LeRobotWriter(tmp_path / "plain", 50, {
        "observation.state": {"dtype": "float32", "shape": [46], "names": None},
        "action": {"dtype": "float32", "shape": [64], "names": None}})
    tokens = np.random.default_rng(0).uniform(-1, 1, (12, 64)).astype(np.float32)
    w.add_episode({"observation.state": np.zeros((12, 46), np.float32), "action": tokens}, "t")
    ds = LeRobotDataset(w.finalize())
    assert not (ds.root / "meta/modality.json").exists() and ds.modality == {}
    assert ds.feature("action.motion_token")["shape"] == [64]
    np.testing.assert_array_equal(ds.load_episode(0, ["action.motion_token"])
                                  ["action.motion_token"], tokens)
    assert ds.feature("action.left_hand") is None  # only the motion tokens are implied
