"""The LeRobot plugin's library half, without LeRobot: LeRobot-shaped batches (every key read at
the policy's frame offsets, `<key>_is_pad` flags, edge frames repeated) map to exactly the
windows our own loader builds, and the inference path calibrates and remembers the skin."""

from __future__ import annotations

import numpy as np
import pytest
import torch

pytest.importorskip("pyarrow")
pytest.importorskip("av")

from univlat.data.lerobot import LeRobotDataset
from univlat.data.lerobot_source import DatasetKeys, load_episodes
from univlat.data.report import episodes_to_lerobot
from univlat.data.skin_fit import fit_skin
from univlat.data.synthetic import make_backtap_episodes
from univlat.model.lerobot_adapter import (
    BASELINE_PREFIX,
    IMAGE_PREFIX,
    STATE,
    TACTILE_PREFIX,
    LeRobotBatches,
    _frame_latents,
)
from univlat.tactile.layout import jq_garment
from univlat.tactile.preprocess import TactilePreprocessor, estimate_baseline

VIEWS = ("ego_view_left", "ego_view_right")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    episodes = make_backtap_episodes(3, seed=1, frames=40)
    return episodes_to_lerobot(episodes, tmp_path_factory.mktemp("ds") / "syn", jq_garment(),
                               codec="libx264")


def _lerobot_item(arrays: dict, t: int, offsets: list[int], chunk: int) -> dict:
    """What LeRobot's reader gives for anchor t: every key at t + offset, clamped to the
    episode, with `<key>_is_pad` where clamped; the action chunk likewise."""
    T = len(arrays[STATE])
    idx = np.asarray([t + o for o in offsets])
    pad = (idx < 0) | (idx > T - 1)
    idx = idx.clip(0, T - 1)
    item = {}
    for key, arr in arrays.items():
        if key == "action":
            a = np.arange(t, t + chunk)
            item["action"] = torch.from_numpy(arr[a.clip(0, T - 1)])
            item["action_is_pad"] = torch.from_numpy(a > T - 1)
            continue
        x = arr[idx]
        if key.startswith(IMAGE_PREFIX):  # (T, H, W, 3) uint8 -> (T, 3, H, W) in [0, 1]
            x = x.transpose(0, 3, 1, 2).astype(np.float32) / 255
        item[key] = torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))
        item[f"{key}_is_pad"] = torch.from_numpy(pad)
    return item


def test_lerobot_windows_carry_the_features_of_our_loader(dataset):
    layout = jq_garment()
    keys = [STATE, "action", *[TACTILE_PREFIX + d for d in layout.device_names],
            *[IMAGE_PREFIX + v for v in VIEWS]]
    loader = TactilePreprocessor(layout, 2.0)
    ours = load_episodes([dataset], loader, DatasetKeys(action="action"), progress=False)
    ours_scale = loader.region_scale  # fitted by our loader on the way
    fit = fit_skin(dataset, layout, 2.0, 10)
    pre = TactilePreprocessor(layout, 2.0, region_scale=fit.region_scale)
    ds = LeRobotDataset(dataset)
    batches = LeRobotBatches(VIEWS, pre, history=4, futures=4, visual_futures=True)
    offsets = batches.observation_offsets
    assert offsets == [-3, -2, -1, 0, 1, 2, 3, 4]
    for e in range(3):
        arrays = ds.load_episode(e, keys)
        T = len(arrays[STATE])
        for t in (0, 2, T // 2, T - 3, T - 1):  # both edges: history and future padding
            item = _lerobot_item(arrays, t, offsets, 40)
            batch = {k: v[None] for k, v in item.items()}
            for d in layout.device_names:
                batch[BASELINE_PREFIX + d] = torch.from_numpy(fit.baselines[d][e])[None]
            batch["task"] = ["tap"]
            out = batches.training_batch(batch)
            feats = ours[e].tactile  # (T, F), each episode's baseline and the fitted scale
            hist = np.clip(np.arange(t - 3, t + 1), 0, T - 1)
            fut = np.clip(np.arange(t + 1, t + 5), 0, T - 1)
            np.testing.assert_allclose(out["tactile"][0].numpy(), feats[hist], atol=1e-6)
            np.testing.assert_allclose(out["tactile_future"][0].numpy(), feats[fut], atol=1e-6)
            np.testing.assert_array_equal(out["tactile_history_is_pad"][0].numpy(),
                                          np.arange(t - 3, t + 1) < 0)
            np.testing.assert_array_equal(out["future_is_pad"][0].numpy(),
                                          np.arange(t + 1, t + 5) > T - 1)
            np.testing.assert_array_equal(out["state"][0].numpy(), arrays[STATE][t])
            np.testing.assert_array_equal(out["state_future"][0].numpy(), arrays[STATE][fut])
            assert out["images"].shape == (1, 2, 3, 64, 64)
            assert out["images_future"].shape == (1, 4, 2, 3, 64, 64)  # (B, K, V, 3, H, W)
            np.testing.assert_array_equal(  # view 1 of future 2 is frame t+3's right view
                out["images_future"][0, 2, 1].numpy(),
                batch[IMAGE_PREFIX + VIEWS[1]][0, 6].numpy())
            assert out["action_is_pad"][0].sum() == max(0, t + 40 - T)
    np.testing.assert_array_equal(fit.region_scale, ours_scale)


def test_the_skin_fit_holds_each_episodes_baseline(dataset):
    layout = jq_garment()
    fit = fit_skin(dataset, layout, 2.0, 10)
    ds = LeRobotDataset(dataset)
    for e in range(3):
        raw = ds.load_episode(e, [TACTILE_PREFIX + "torso"])[TACTILE_PREFIX + "torso"]
        np.testing.assert_allclose(fit.baselines["torso"][e], estimate_baseline(raw, 10))
    assert fit_skin(dataset, layout, 2.0, 10) is fit  # cached: the policy and its processor
    assert fit_skin(dataset, layout, 3.0, 10) is not fit


def test_a_batch_read_without_the_policys_offsets_is_refused():
    batches = LeRobotBatches(VIEWS, TactilePreprocessor(jq_garment()), 4, 0, False)
    with pytest.raises(ValueError, match=r"expected \(B, 4, \.\.\.\).*observation_delta_indices"):
        batches.training_batch({STATE: torch.zeros(2, 46)})
    batch = {STATE: torch.zeros(2, 4, 46), "action": torch.zeros(2, 40, 64)}
    batch.update({TACTILE_PREFIX + d.name: torch.zeros(2, 4, d.channels)
                  for d in jq_garment().devices})
    with pytest.raises(KeyError, match="univlat_skin_baseline"):
        batches.training_batch(batch)


def test_inference_calibrates_the_skin_online_and_keeps_its_history():
    layout = jq_garment()
    pre = TactilePreprocessor(layout, 2.0)
    batches = LeRobotBatches(VIEWS, pre, history=4, futures=0, visual_futures=False,
                             baseline_frames=3)
    rng = np.random.default_rng(0)
    rest = {d.name: rng.uniform(20, 30, (2, d.channels)).astype(np.float32)
            for d in layout.devices}
    seen = []
    for k in range(6):
        raw = {d: v + rng.normal(0, 0.5, v.shape).astype(np.float32) for d, v in rest.items()}
        if k == 5:
            raw["torso"][:, 10] += 40  # a touch after calibration
        seen.append(raw)
        obs = {STATE: torch.zeros(2, 46), "task": ["tap", "tap"]}
        obs.update({IMAGE_PREFIX + v: torch.zeros(2, 3, 8, 8) for v in VIEWS})
        obs.update({TACTILE_PREFIX + d: torch.from_numpy(x) for d, x in raw.items()})
        out = batches.step_batch(obs)
        if k == 0:  # the first frame stands in for the three before it
            assert torch.equal(out["tactile"][:, 0], out["tactile"][:, 3])
    base = {d: np.stack([seen[i][d] for i in range(3)]).mean(0) for d in rest}  # frames 0-2
    expected = pre({d: x for d, x in seen[5].items()}, base)
    np.testing.assert_allclose(out["tactile"][:, -1].numpy(), expected, atol=1e-5)
    assert out["tactile"].shape == (2, 4, pre.feature_dim)
    assert out["images"].shape == (2, 2, 3, 8, 8) and out["instruction"] == ["tap", "tap"]
    assert float(out["tactile"][:, -1].abs().sum()) > 0  # the touch came through
    obs[STATE] = torch.zeros(3, 46)
    with pytest.raises(ValueError, match="call reset"):
        batches.step_batch({**obs, **{TACTILE_PREFIX + d: torch.zeros(3, c)
                                      for d, c in ((d.name, d.channels)
                                                   for d in layout.devices)}})
    batches.reset()
    del obs[IMAGE_PREFIX + VIEWS[1]]
    with pytest.raises(KeyError, match="ego_view_right"):
        batches.step_batch(obs)


def test_future_frames_reach_a_pretrained_vlm_as_uint8_frames():
    seen = {}

    def encode(frames):
        seen["frames"] = frames
        return torch.arange(len(frames), dtype=torch.float32)[:, None].repeat(1, 5)

    future = torch.rand(2, 4, 2, 3, 6, 7)  # (B, K, V, 3, H, W)
    z = _frame_latents(encode, future)
    assert seen["frames"].shape == (8, 2, 6, 7, 3) and seen["frames"].dtype == np.uint8
    np.testing.assert_array_equal(
        seen["frames"][5, 1], (future[1, 1, 1].permute(1, 2, 0) * 255).round().byte().numpy())
    assert z.shape == (2, 4, 5) and z[1, 1, 0] == 5  # row b * K + k
