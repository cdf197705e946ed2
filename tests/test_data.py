from __future__ import annotations

import numpy as np
import pytest
import torch

from univlat.config import JQ_REGION_DIMS
from univlat.data.episodes import Episode
from univlat.data.normalize import Normalizer, compute_stats
from univlat.data.synthetic import BackTapTask, make_backtap_episodes
from univlat.data.windows import WindowDataset, collate_windows


def _episode(T: int, offset: float = 0.0) -> Episode:
    t = np.arange(T, dtype=np.float32)[:, None] + offset
    return Episode(instruction="x", state=np.repeat(t, 3, 1), action=np.repeat(t, 2, 1),
                   tactile=np.repeat(t, 5, 1))


def test_window_at_episode_start_pads_history_with_the_first_frame():
    ds = WindowDataset([_episode(50)], history=4, horizon=4, chunk=40)
    s = ds[0]
    assert s["tactile_history_is_pad"].tolist() == [True, True, True, False]
    assert s["tactile"][:, 0].tolist() == [0, 0, 0, 0]
    s = ds[2]
    assert s["tactile_history_is_pad"].tolist() == [True, False, False, False]
    assert s["tactile"][:, 0].tolist() == [0, 0, 1, 2]


def test_window_at_episode_end_pads_futures_and_chunk_without_crossing():
    ds = WindowDataset([_episode(50), _episode(30, offset=1000.0)], chunk=40)
    s = ds[47]  # t = 47 of episode 0: futures 48, 49, pad, pad; chunk 47..49 then pads
    assert s["future_is_pad"].tolist() == [False, False, True, True]
    assert s["tactile_future"][:, 0].tolist() == [48, 49, 49, 49]
    assert s["action_is_pad"].sum() == 37
    assert s["action"][:3, 0].tolist() == [47, 48, 49]
    assert float(s["action"][3:].max()) == 49.0  # never a value from episode 1
    s = ds[50]  # first frame of episode 1
    assert ds.anchor(50) == (1, 0)
    assert s["tactile"][:, 0].tolist() == [1000.0] * 4
    assert s["tactile_history_is_pad"].tolist() == [True, True, True, False]


def test_collate_stacks_tensors_and_keeps_strings():
    ds = WindowDataset([_episode(10)], chunk=5)
    b = collate_windows([ds[0], ds[1]])
    assert b["action"].shape == (2, 5, 2)
    assert b["instruction"] == ["x", "x"]


def test_episode_validation_names_the_key():
    with pytest.raises(ValueError, match="action has 9 frames"):
        Episode("x", np.zeros((10, 3)), np.zeros((9, 2)), np.zeros((10, 5)))


def test_min_max_normalisation_matches_hand_values_and_guards_constant_channels():
    x = np.array([[0.0, 5.0, 1.0], [10.0, 5.0, 3.0]])
    norm = Normalizer({"state": compute_stats(x)}, {"state": "min_max"})
    y = norm.normalize("state", np.array([[5.0, 5.0, 3.0]]))
    np.testing.assert_allclose(y, [[0.0, 0.0, 1.0]])  # constant channel -> 0, no blow-up
    back = norm.unnormalize("state", np.array([[-1.0, 0.7, 0.0]]))
    np.testing.assert_allclose(back, [[0.0, 5.0, 2.0]])
    with pytest.raises(ValueError, match="expected last dimension 3"):
        norm.normalize("state", np.zeros((1, 4)))


def test_normaliser_round_trips_through_json(tmp_path):
    eps = [_episode(20)]
    norm = Normalizer.fit(eps)
    norm.save(tmp_path / "n.json")
    again = Normalizer.load(tmp_path / "n.json")
    x = np.random.default_rng(0).normal(size=(4, 2)).astype(np.float32)
    np.testing.assert_array_equal(norm.normalize("action", x), again.normalize("action", x))
    with pytest.raises(KeyError, match="'stats'"):
        Normalizer.from_dict({"modes": {}})


def test_synthetic_touch_lives_on_the_back_and_drives_the_command():
    task = BackTapTask()
    eps = make_backtap_episodes(6, seed=3, frames=200, task=task)
    lo = sum(JQ_REGION_DIMS[:1])
    back = slice(lo, lo + JQ_REGION_DIMS[1])
    for ep in eps:
        touch = ep.extras["touch"]
        assert 0 < touch.mean() < 1
        activity = ep.tactile[:, back].sum(1)
        assert activity[touch].min() > activity[~touch].mean()
        walking = task.is_walk(ep.action)
        # the command follows touch within the 0.1 s ramp
        assert (walking == touch).mean() > 0.9
        assert ep.images.shape == (200, 2, 64, 64, 3)
        assert np.all(ep.state[:, 29:43] == 0)  # hand placeholders stay constant


def test_synthetic_state_and_images_carry_no_touch_information():
    eps = make_backtap_episodes(20, seed=4, frames=200)
    touch = np.concatenate([e.extras["touch"] for e in eps]).astype(float)
    state = np.concatenate([e.state[:, :29] for e in eps])
    img = np.concatenate([e.images.reshape(200, -1).mean(1) for e in eps])
    for signal in (*state.T, img):
        assert abs(np.corrcoef(signal, touch)[0, 1]) < 0.25


def test_window_tensors_are_float32():
    ds = WindowDataset(make_backtap_episodes(1, frames=60), chunk=40)
    s = ds[10]
    assert s["tactile"].dtype == torch.float32 and s["images"].dtype == torch.uint8
    assert s["images"].shape == (2, 3, 64, 64)
    assert s["images_future"].shape == (4, 2, 3, 64, 64)
