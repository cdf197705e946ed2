"""Statistics of data given in parts: exact moments, quantiles to one histogram bin."""

from __future__ import annotations

import numpy as np
import pytest

from univlat.data.normalize import Normalizer, compute_stats
from univlat.data.synthetic import make_backtap_episodes
from univlat.streaming_stats import RunningStats, StreamingQuantiles
from univlat.tactile.layout import jq_garment
from univlat.tactile.preprocess import RegionScaleFit, TactilePreprocessor


def _parts(rng):
    """Three channels whose range grows down and up after the first part; one constant."""
    return [np.stack([rng.normal(0, s, n) + m, rng.uniform(lo, hi, n), np.full(n, 3.0)], 1)
            for n, s, m, lo, hi in ((50, 0.1, 0.0, 0, 1), (400, 1.0, -5.0, -2, 1),
                                    (300, 3.0, 8.0, 0, 40), (1, 0.0, 100.0, -90, 0))]


@pytest.mark.parametrize("q", [0.01, 0.1, 0.5, 0.9, 0.99])
def test_quantiles_of_parts_match_numpy_to_one_bin(q):
    parts = _parts(np.random.default_rng(0))
    every = np.concatenate(parts)
    sq = StreamingQuantiles(3, bins=1024)
    for part in parts:
        sq.add(part)
    want = np.quantile(every, q, axis=0)
    span = every.max(0) - every.min(0)
    # one bin of a range at most 4x the data's
    assert np.all(np.abs(sq.quantile(q) - want) <= 4 * span / 1024 + 1e-12)
    assert sq.quantile(q)[2] == 3.0  # a constant channel is exact
    assert sq.count == len(every)


def test_quantile_extremes_are_exact_and_bad_input_is_refused():
    sq = StreamingQuantiles(2, bins=64)
    sq.add(np.array([[1.0, -4.0], [7.5, 2.0]]))
    sq.add(np.array([[-3.0, 10.0]]))
    np.testing.assert_array_equal(sq.quantile(0.0), [-3.0, -4.0])
    np.testing.assert_array_equal(sq.quantile(1.0), [7.5, 10.0])
    with pytest.raises(ValueError, match="expected 2 channels"):
        sq.add(np.zeros((4, 3)))
    with pytest.raises(ValueError, match="finite"):
        sq.add(np.array([[np.nan, 0.0]]))
    with pytest.raises(ValueError, match="q in"):
        sq.quantile(1.5)
    with pytest.raises(ValueError, match="no data"):
        StreamingQuantiles(1).quantile(0.5)


def test_running_stats_equal_compute_stats_over_the_concatenation():
    parts = _parts(np.random.default_rng(1))
    every = np.concatenate(parts)
    running = RunningStats()
    for part in parts:
        running.add(part)
    got, want = running.result(), compute_stats(every)
    for key in ("min", "max", "mean", "std"):
        np.testing.assert_allclose(got[key], want[key], rtol=1e-12, atol=1e-12)
    span = every.max(0) - every.min(0)
    for key in ("q01", "q99"):
        assert np.all(np.abs(np.subtract(got[key], want[key])) <= 4 * span / 8192 + 1e-12)
    assert got["count"] == want["count"] == [len(every)]


def test_normalizer_fit_reads_episode_by_episode_with_the_exact_ranges():
    eps = make_backtap_episodes(3, seed=2, frames=60)
    norm = Normalizer.fit(eps)
    state = np.concatenate([e.state for e in eps])
    np.testing.assert_allclose(norm.stats["state"]["min"], state.min(0), rtol=0, atol=0)
    np.testing.assert_allclose(norm.stats["state"]["max"], state.max(0), rtol=0, atol=0)
    np.testing.assert_allclose(norm.stats["state"]["mean"], state.astype(np.float64).mean(0),
                               rtol=1e-9, atol=1e-9)


def test_region_scale_fitted_per_episode_matches_the_quantile_of_all_contact():
    layout = jq_garment()
    pre = TactilePreprocessor(layout, deadband=2.0)
    rng = np.random.default_rng(3)
    episodes = []
    for _ in range(3):
        frames = {d.name: np.zeros((40, d.channels), np.uint8) for d in layout.devices}
        chest = layout.regions[0].channels
        frames["torso"][:, chest[:5]] = rng.integers(0, 200, (40, 5))
        episodes.append(frames)
    scale = pre.fit_region_scale(episodes, quantile=0.99)
    values = np.concatenate([pre.unscaled_features(f)[0].ravel() for f in episodes])
    want = np.quantile(values[values > 0], 0.99)
    assert abs(scale[0] - want) <= 4 * values.max() / 65536 + 1e-6
    assert np.all(scale[1:] == 1.0)  # no contact: scale 1, not a division by ~0
    fit = RegionScaleFit(len(layout.regions))
    assert np.all(fit.result() == 1.0)
