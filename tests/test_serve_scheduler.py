"""Chunk scheduling and the validity check, on a fake clock."""

from __future__ import annotations

import numpy as np
import pytest

from univlat.serve.scheduler import ChunkScheduler, SchedulerSettings
from univlat.serve.validity import ChunkValidator


def chunk(value: float = 0.0, H: int = 40, D: int = 64) -> np.ndarray:
    """Token k carries k / 100 in dim 0 (the played index is readable) and value / 10 in dim 1
    (which chunk it came from)."""
    c = np.zeros((H, D), np.float32)
    c[:, 0] = np.arange(H) / 100
    c[:, 1] = value / 10
    return c


def played_index(token: np.ndarray, value: float) -> int:
    assert float(token[1]) == pytest.approx(value / 10), "token from another chunk"
    return round(float(token[0]) * 100)


def test_trigger_rules_fake_clock():
    s = ChunkScheduler()
    assert s.should_request(0.0)  # no chunk: always
    s.request_sent()
    assert not s.should_request(0.0) and not s.should_request(5.0)  # never while pending
    assert s.result_arrived(chunk(), observation_time=0.0, now=0.10)
    assert not s.should_request(0.10 + 0.39)  # 0.4 s after the result was consumed
    assert s.should_request(0.10 + 0.40)
    s.request_sent()
    assert not s.result_arrived(chunk() * np.nan, 0.5, 0.6)  # rejected: still counts as consumed
    assert not s.should_request(0.6 + 0.3) and s.should_request(0.6 + 0.4)
    s.request_sent()
    s.request_failed(now=2.0)
    assert s.failed == 1 and not s.pending
    assert s.should_request(2.4) and not s.should_request(2.39)


@pytest.mark.parametrize(("delay", "expected"), [(0.0, 0), (0.009, 0), (0.011, 1), (0.1, 5),
                                                 (0.5, 25), (0.79, 39), (0.81, 39), (3.0, 39),
                                                 (-0.5, 0)])
def test_start_index_is_clipped_rounded_delay(delay, expected):
    s = ChunkScheduler()
    s.request_sent()
    s.result_arrived(chunk(1.0), observation_time=10.0, now=10.0 + delay)
    assert s.last_start_index == expected
    assert played_index(s.next_token(), 1.0) == expected


def test_hard_swap_and_hold_last_token():
    s = ChunkScheduler()
    assert s.next_token() is None  # nothing before the first chunk
    s.request_sent()
    s.result_arrived(chunk(1.0), 0.0, 0.1)  # start index 5
    played = [played_index(s.next_token(), 1.0) for _ in range(40)]
    assert played[:3] == [5, 6, 7] and played[34] == 39 and played[-1] == 39  # held at the end
    s.request_sent()
    s.result_arrived(chunk(3.0), observation_time=1.0, now=1.2)  # start index 10, hard swap
    assert played_index(s.next_token(), 3.0) == 10
    assert played_index(s.next_token(), 3.0) == 11


def test_result_later_than_one_chunk_plays_its_last_token():
    s = ChunkScheduler()
    s.request_sent()
    s.result_arrived(chunk(2.0), observation_time=0.0, now=1.3)  # 65 ticks late
    assert s.last_start_index == 39
    assert all(played_index(s.next_token(), 2.0) == 39 for _ in range(3))


def test_rejected_chunk_keeps_current_one_playing():
    s = ChunkScheduler()
    s.request_sent()
    s.result_arrived(chunk(1.0), 0.0, 0.0)
    s.next_token()
    s.request_sent()
    bad = chunk(5.0)
    bad[3, 7] = 2.0
    assert not s.result_arrived(bad, 0.02, 0.04)
    assert s.rejected == 1 and "max |token| 2.000" in s.last_verdict.reason
    assert played_index(s.next_token(), 1.0) == 1  # the old chunk, uninterrupted


@pytest.mark.parametrize(("mutate", "reason"), [
    (lambda c: c.__setitem__((0, 0), np.nan), "non-finite"),
    (lambda c: c.__setitem__((39, 63), np.inf), "non-finite"),
    (lambda c: c.__setitem__((10, 2), -1.26), "max |token| 1.260 > 1.25 at step 10, dim 2"),
])
def test_validity_rejects_nan_inf_out_of_range(mutate, reason):
    c = chunk(0.0)
    mutate(c)
    v = ChunkValidator()(c)
    assert not v.ok and reason in v.reason


@pytest.mark.parametrize("shape", [(39, 64), (40, 63), (1, 40, 64), (40,)])
def test_validity_rejects_wrong_shape(shape):
    v = ChunkValidator()(np.zeros(shape, np.float32))
    assert not v.ok and "expected shape (40, 64)" in v.reason


def test_validity_accepts_in_range_and_bound_is_configurable():
    c = chunk(0.0)
    c[0, 0] = 1.25
    assert ChunkValidator()(c).ok
    assert not ChunkValidator(bound=1.0)(c).ok
    assert not ChunkValidator()([[0.0] * 64] * 40).ok  # a list is not a chunk


def test_blending_crossfades_into_the_new_chunk():
    s = ChunkScheduler(SchedulerSettings(blend_steps=3))
    s.request_sent()
    s.result_arrived(np.zeros((40, 64), np.float32), 0.0, 0.0)
    s.next_token()
    s.request_sent()
    s.result_arrived(np.ones((40, 64), np.float32), 0.02, 0.02)
    values = [float(s.next_token()[0]) for _ in range(5)]
    np.testing.assert_allclose(values, [0.25, 0.5, 0.75, 1.0, 1.0])


def test_temporal_ensemble_weights_newest_highest():
    s = ChunkScheduler(SchedulerSettings(ensemble_decay=np.log(2.0), ensemble_chunks=2))
    s.request_sent()
    s.result_arrived(np.zeros((40, 64), np.float32), 0.0, 0.0)
    s.request_sent()
    s.result_arrived(np.full((40, 64), 3.0, np.float32) / 3, 0.0, 0.0)  # weights 1 and 1/2
    np.testing.assert_allclose(float(s.next_token()[0]), 2 / 3, rtol=1e-6)
    with pytest.raises(ValueError, match="choose one of"):
        ChunkScheduler(SchedulerSettings(blend_steps=2, ensemble_decay=0.1))


def test_rtc_request_carries_the_plan_from_the_tick_just_played():
    s = ChunkScheduler(SchedulerSettings(rtc=True))
    assert s.rtc_request(3) == {}
    s.request_sent()
    s.result_arrived(chunk(1.0), 0.0, 0.1)  # start index 5
    for _ in range(3):
        s.next_token()  # played 5, 6, 7
    req = s.rtc_request(latency_ticks=2)
    prev = req["rtc.prev_actions"]
    assert prev.shape == (40, 64) and req["rtc.delay_steps"] == 2
    assert req["rtc.execute_steps"] == 7  # the old chunk's plan runs out 33 steps in
    assert [round(float(v) * 100) for v in prev[:3, 0]] == [7, 8, 9]
    assert round(float(prev[-1, 0]) * 100) == 39  # held
    with pytest.raises(ValueError, match="choose one of"):
        ChunkScheduler(SchedulerSettings(rtc=True, blend_steps=2))
