from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from univlat.config import JQ_REGION_DIMS, JQ_REGION_NAMES
from univlat.tactile.layout import LayoutError, SkinLayout, jq_garment, load_layout
from univlat.tactile.preprocess import (
    TactilePreprocessor,
    correct,
    estimate_baseline,
    latest_sample_index,
    load_calibration,
)


def _blank(T: int = 1) -> dict[str, np.ndarray]:
    return {d: np.zeros((T, 256), np.uint8) for d in ("torso", "left_arm", "right_arm")}


def test_jq_garment_matches_the_paper():
    layout = jq_garment()
    assert layout.num_valid == 624
    assert len(layout.valid_channels("torso")) == 112
    assert len(layout.valid_channels("left_arm")) == 256
    assert layout.region_names == JQ_REGION_NAMES
    assert layout.feature_dims == JQ_REGION_DIMS  # what the model config expects
    assert [r.grid for r in layout.regions[:6]] == [(6, 8), (5, 8), (2, 4), (2, 4), (1, 4), (1, 4)]


def test_a_press_on_each_region_lights_that_region_only():
    pre = TactilePreprocessor(jq_garment(), deadband=2.0)
    offsets = np.cumsum((0, *JQ_REGION_DIMS))
    for r, region in enumerate(pre.layout.regions):
        frames = _blank()
        cell = len(region.channels) // 2
        frames[region.device][0, region.channels[cell]] = 200
        feats = pre(frames)[0]
        lit = np.flatnonzero(feats)
        assert lit.size == 1 and offsets[r] <= lit[0] < offsets[r + 1], region.name
        if region.kind == "patch":
            assert lit[0] == offsets[r] + cell and feats[lit[0]] == 200
        else:  # sleeve: the axial ring of that cell, averaged over 16 around the arm
            assert lit[0] == offsets[r] + cell // region.grid[1]
            assert feats[lit[0]] == pytest.approx(200 / 16)


def test_baseline_and_deadband_on_hand_computed_values():
    raw = np.array([[10, 12, 13, 9, 40]], dtype=np.uint8)
    base = np.array([10, 10, 10, 10, 10], dtype=np.float32)
    # residuals 0, 2, 3, -1, 30 -> clip at 0 -> deadband 3 zeroes below 3
    np.testing.assert_array_equal(correct(raw, base, deadband=3.0), [[0, 0, 3, 0, 30]])
    np.testing.assert_array_equal(correct(raw, base, deadband=0.0), [[0, 2, 3, 0, 30]])
    frames = np.array([[10, 20], [12, 22], [50, 90]], dtype=np.uint8)
    np.testing.assert_allclose(estimate_baseline(frames, frames=2), [11, 21])


def test_sleeve_pooling_is_invariant_to_rotating_the_sleeve():
    layout = jq_garment()
    pre = TactilePreprocessor(layout, deadband=2.0)
    rng = np.random.default_rng(0)
    frames = {d: rng.integers(0, 256, (3, 256)).astype(np.uint8) for d in layout.device_names}
    arm = layout.regions[6]
    grid = np.empty((3, 16, 16), np.uint8)
    grid.reshape(3, -1)[:] = frames["left_arm"][:, list(arm.channels)]
    rotated = {**frames, "left_arm": frames["left_arm"].copy()}
    rotated["left_arm"][:, list(arm.channels)] = np.roll(grid, 5, axis=2).reshape(3, -1)
    a, b = pre(frames), pre(rotated)
    np.testing.assert_allclose(a, b, rtol=1e-6)
    shifted_axially = {**frames, "left_arm": frames["left_arm"].copy()}
    shifted_axially["left_arm"][:, list(arm.channels)] = np.roll(grid, 3, axis=1).reshape(3, -1)
    assert not np.allclose(pre(shifted_axially), a)  # the axial profile is kept


def test_numpy_and_torch_give_the_same_numbers():
    layout = jq_garment()
    rng = np.random.default_rng(1)
    frames = {d: rng.integers(0, 256, (4, 5, 256)).astype(np.uint8) for d in layout.device_names}
    base = {d: rng.uniform(0, 30, 256).astype(np.float32) for d in layout.device_names}
    pre = TactilePreprocessor(layout, deadband=4.0, baseline=base,
                              region_scale=rng.uniform(1, 50, 8))
    out_np = pre(frames)
    out_t = pre({k: torch.from_numpy(v) for k, v in frames.items()})
    assert out_np.shape == out_t.shape == (4, 5, 144)
    np.testing.assert_allclose(out_t.numpy(), out_np, rtol=1e-6, atol=1e-6)


def test_region_scale_from_statistics_guards_silent_regions():
    layout = jq_garment()
    pre = TactilePreprocessor(layout, deadband=2.0)
    frames = _blank(10)
    frames["torso"][:, layout.regions[0].channels[0]] = np.arange(10) * 10  # chest only
    scale = pre.fit_region_scale([frames], quantile=1.0)
    assert scale[0] == pytest.approx(90.0)
    assert np.all(scale[1:] == 1.0)  # never touched: no division by ~0
    assert pre(frames)[9, 0] == pytest.approx(1.0)
    again = TactilePreprocessor.from_dict(json.loads(json.dumps(pre.to_dict())))
    np.testing.assert_array_equal(again(frames), pre(frames))


def test_resampling_takes_the_latest_sample_at_or_before_each_grid_time():
    sensor = np.array([0.000, 0.011, 0.019, 0.031, 0.040, 0.052])  # ~100 Hz with jitter
    grid = np.array([-0.01, 0.0, 0.02, 0.04, 0.06])  # 50 Hz
    idx, valid = latest_sample_index(sensor, grid)
    assert idx.tolist() == [0, 0, 2, 4, 5]
    assert valid.tolist() == [False, True, True, True, True]
    with pytest.raises(ValueError, match=r"not sorted: t\[1\]=0.02 > t\[2\]=0.01"):
        latest_sample_index(np.array([0.0, 0.02, 0.01]), grid)


def test_layout_validation_names_the_problem(tmp_path):
    data = jq_garment().to_dict()
    data["regions"][1]["channels"][0] = data["regions"][0]["channels"][0]
    with pytest.raises(LayoutError, match="already used by region 'chest'"):
        SkinLayout.from_dict(data)
    data = jq_garment().to_dict()
    data["regions"][2]["grid"] = [3, 4]
    with pytest.raises(LayoutError, match="grid 3 x 4 needs 12 channels, got 8"):
        SkinLayout.from_dict(data)
    data = jq_garment().to_dict()
    data["regions"][4]["channels"][0] = 300
    with pytest.raises(LayoutError, match=r"channel 300 outside device 'torso' range \[0, 256\)"):
        SkinLayout.from_dict(data)
    data = jq_garment().to_dict()
    data["regions"][0]["device"] = "vest"
    with pytest.raises(LayoutError, match="device 'vest' is not one of"):
        SkinLayout.from_dict(data)
    path = tmp_path / "skin.json"
    jq_garment().save(path)
    assert load_layout(path) == jq_garment()
    path.write_text("{not json")
    with pytest.raises(LayoutError, match="not valid JSON"):
        load_layout(path)


def test_yaml_layouts_and_calibration_files(tmp_path):
    yaml = pytest.importorskip("yaml")
    small = {"name": "hand", "devices": [{"name": "palm", "channels": 4}],
             "regions": [{"name": "palm", "device": "palm", "grid": [2, 2],
                          "channels": [3, 2, 1, 0]}]}
    (tmp_path / "hand.yaml").write_text(yaml.safe_dump(small))
    layout = load_layout(tmp_path / "hand.yaml")
    pre = TactilePreprocessor(layout, deadband=0.0)
    np.testing.assert_array_equal(pre({"palm": np.array([[1, 2, 3, 4]])}), [[4, 3, 2, 1]])
    (tmp_path / "cal.json").write_text(json.dumps({"baseline": {"palm": [1, 1, 1]}}))
    with pytest.raises(ValueError, match="expected 4 values"):
        load_calibration(tmp_path / "cal.json", layout)
    with pytest.raises(KeyError, match="missing device 'palm'"):
        pre({"hand": np.zeros((1, 4))})
