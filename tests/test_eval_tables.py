"""Metric and interval math against hand computation; tables and the results log."""

from __future__ import annotations

import json

import pytest

from univlat.eval.results import ResultsLog, read_results
from univlat.eval.stats import format_rate, mean_rate_interval, stage_score, wilson_interval
from univlat.eval.tables import (
    ablation_table,
    seed_table,
    stage_table,
    success_table,
    validity_table,
)


@pytest.mark.parametrize(("k", "n", "lo", "hi"), [
    (8, 10, 0.4902, 0.9433),  # p = .8, z = 1.96: centre .7167, half-width .2266
    (0, 10, 0.0, 0.2775),     # z^2 / (n + z^2)
    (10, 10, 0.7225, 1.0),
    (17, 20, 0.6396, 0.9476),
])
def test_wilson_interval_by_hand(k, n, lo, hi):
    low, high = wilson_interval(k, n)
    assert low == pytest.approx(lo, abs=1e-4) and high == pytest.approx(hi, abs=1e-4)


def test_the_average_interval_is_around_the_mean_of_the_task_rates():
    """Avg. is the mean of per-task rates. With as many rollouts per task its interval is the
    pooled rollouts'; with a task on two seeds (20 rollouts) beside one on one (10) the pooled
    rate (21/30 = 70 %) is not that mean (55 %), and the interval must be around the mean:
    Wilson at the effective count 2^2 / (1/20 + 1/10) = 26.7, by hand."""
    mean, lo, hi = mean_rate_interval([(8, 10), (7, 10)])
    assert mean == pytest.approx(0.75)
    assert (lo, hi) == pytest.approx(wilson_interval(15, 20))
    mean, lo, hi = mean_rate_interval([(20, 20), (1, 10)])
    assert mean == pytest.approx(0.55)
    assert lo == pytest.approx(0.3671, abs=1e-4) and hi == pytest.approx(0.7204, abs=1e-4)
    pooled = wilson_interval(21, 30)
    assert pooled[0] > lo + 0.1  # the pooled interval sits on 70 %, not on the mean
    table = success_table([{"task": t, "variant": "univlat", "seed": s, "episode": i,
                            "success": ok} for t, s, n, k in (("backtap", 42, 10, 10),
                                                             ("backtap", 43, 10, 10),
                                                             ("basket", 42, 10, 1))
                           for i in range(n) for ok in [i < k]])
    assert "| **Avg.** | 55.0 % (N=30) [37-72] |" in table
    with pytest.raises(ValueError, match="no cell"):
        mean_rate_interval([(0, 0)])
    with pytest.raises(ValueError, match="0 <= successes <= n, got 11 of 10"):
        mean_rate_interval([(11, 10)])


def test_wilson_edge_cases_and_format():
    assert wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError, match="0 <= successes <= n"):
        wilson_interval(11, 10)
    assert format_rate(8, 10) == "80 % (8/10) [49-94]"
    assert format_rate(0, 0) == "- (0 rollouts)"


def test_stage_score_on_a_hand_made_log():
    log = [{"sweep": True, "lift": True, "carry": True},
           {"sweep": True, "lift": False, "carry": False},
           {"sweep": False, "lift": False, "carry": False}]
    assert stage_score(log) == pytest.approx(100 / 3 * (1 + 1 / 3 + 0))
    with pytest.raises(ValueError, match="rollout 1 scores stages"):
        stage_score([log[0], {"sweep": True}])
    with pytest.raises(ValueError, match="no rollouts"):
        stage_score([])


def records() -> list[dict]:
    out = []
    for task, variant, k, n in (("backtap", "no_tactile", 0, 10), ("backtap", "univlat", 8, 10),
                                ("sweeping", "no_tactile", 4, 10), ("sweeping", "univlat", 7, 10),
                                ("sweeping", "delta_targets", 2, 10),
                                ("backtap", "delta_targets", 5, 10)):
        out += [{"task": task, "variant": variant, "seed": 42, "episode": 100000 + i,
                 "success": i < k} for i in range(n)]
    return out


def test_success_table_with_averages():
    table = success_table(records(), variants=["no_tactile", "univlat"])
    lines = table.splitlines()
    assert lines[0] == "| Task | No Tactile | Uni-VLaT |"
    assert "| Back-Tap Walking | 0 % (0/10) [0-28] | 80 % (8/10) [49-94] |" in lines
    avg = next(line for line in lines if line.startswith("| **Avg.** |"))
    assert "75.0 % (N=20)" in avg and "20.0 % (N=20)" in avg  # (80 + 70) / 2, (0 + 40) / 2
    no_bt = next(line for line in lines if line.startswith("| **Avg. w/o Back-Tap**"))
    assert "70.0 % (N=10)" in no_bt


def test_ablation_stage_and_validity_tables():
    abl = ablation_table(records())
    assert "| **Full Uni-VLaT** | 70 % (7/10)" in abl
    assert "| Delta Prediction Targets | 20 % (2/10) [6-51] | 50 % (5/10) [24-76] | 35.0 %" in abl
    cleanup = [{"task": "cleanup", "variant": "univlat", "seed": 42, "episode": i,
                "success": i == 0, "stages": {"sweep": True, "lift": i < 2, "carry": i == 0}}
               for i in range(4)]
    st = stage_table(cleanup)
    assert "| Uni-VLaT | 58.3 |" in st  # (3 + 2 + 1 + 1) / 3 / 4 * 100
    dp = [{"task": "backtap", "variant": "diffusion_policy", "backbone": "scratch", "seed": 1,
           "episode": i, "success": False, "chunks": 10, "chunks_rejected": 3}
          for i in range(2)]
    assert "| 6/20 (30.0 %) |" in validity_table(dp)


def test_results_log_appends_dedups_and_tolerates_a_torn_last_line(tmp_path):
    log = ResultsLog(tmp_path / "r" / "results.jsonl")
    for r in records()[:3]:
        log.append(r)
    log.append({**records()[0], "success": True})  # a rerun of episode 100000 replaces it
    assert len(log.read()) == 3 and log.read()[0]["success"] is True
    assert ("backtap", "no_tactile", "embedded", 42, 100001) in log.done_keys()
    with log.path.open("a") as f:
        f.write('{"task": "backtap", "vari')  # power cut mid-write
    assert len(read_results(log.path)) == 3
    with pytest.raises(KeyError, match="missing"):
        log.append({"task": "x"})
    bad = tmp_path / "bad.jsonl"
    bad.write_text("not json\n" + json.dumps(records()[0]) + "\n")
    with pytest.raises(ValueError, match=r"bad\.jsonl:1: not JSON"):
        read_results(bad)


def _cell(task: str, variant: str, seed: int, k: int, n: int = 10) -> list[dict]:
    return [{"task": task, "variant": variant, "seed": seed, "episode": 100000 + i,
             "success": i < k} for i in range(n)]


def test_seed_table_shows_each_training_seed_and_the_spread():
    recs = (_cell("basket", "univlat", 42, 2) + _cell("basket", "univlat", 43, 7)
            + _cell("backtap", "univlat", 42, 10) + _cell("backtap", "univlat", 43, 10)
            + _cell("hugging", "univlat", 42, 1))  # one seed: not in the table
    lines = seed_table(recs).splitlines()
    assert lines[0] == "| Task | Variant | seed 42 | seed 43 | pooled | spread |"
    assert lines[2] == ("| Back-Tap Walking | Uni-VLaT | 10/10 | 10/10 | 100 % (20/20) [84-100] "
                        "| 0 pts |")
    assert lines[3].startswith("| Basket Loading | Uni-VLaT | 2/10 | 7/10 | 45 % (9/20)")
    assert lines[3].endswith("| 50 pts |") and len(lines) == 4
    assert seed_table(_cell("basket", "univlat", 42, 2)) == ""


def test_ablation_table_compares_full_univlat_on_the_ablations_seeds_only():
    recs = (_cell("backtap", "univlat", 42, 6) + _cell("backtap", "univlat", 43, 10)
            + _cell("backtap", "delta_targets", 42, 5))
    abl = ablation_table(recs, tasks=("backtap",))
    assert "| **Full Uni-VLaT** | 60 % (6/10)" in abl  # not 16/20 pooled with seed 43
    assert "| Delta Prediction Targets | 50 % (5/10)" in abl
