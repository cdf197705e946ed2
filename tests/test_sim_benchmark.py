"""The benchmark's table and settings (the end-to-end run is the README's main job)."""

from __future__ import annotations

import json

import pytest

from univlat.eval.benchmark import BenchmarkSettings, format_success_table, run_benchmark
from univlat.eval.experiment import ALL_TASKS
from univlat.sim.record import check_recording


def _rows(task, variant, successes, episodes, stages=None):
    return [{"task": task, "variant": variant, "seed": 42, "episode": 100000 + i,
             "success": i < successes, **({"stages": stages(i)} if stages else {})}
            for i in range(episodes)]


def test_success_table_rows_columns_average_with_intervals():
    records = (_rows("backtap", "no_tactile", 0, 10) + _rows("backtap", "univlat", 9, 10)
               + _rows("cleanup", "no_tactile", 1, 10) + _rows("cleanup", "univlat", 5, 10))
    lines = format_success_table(records).splitlines()
    assert lines[0] == "| Task | No Tactile | Uni-VLaT |"
    assert lines[2] == "| Back-Tap Walking | 0 % (0/10) [0-28] | 90 % (9/10) [60-98] |"
    assert lines[3] == "| Composed Cleanup | 10 % (1/10) [2-40] | 50 % (5/10) [24-76] |"
    assert lines[4].startswith("| **Avg.** | 5.0 % (N=20)") and "70.0 % (N=20)" in lines[4]


def test_full_settings_cover_every_task_and_keep_overrides():
    full = BenchmarkSettings.full(steps=5)
    assert full.tasks == ALL_TASKS and "tactile_pred" in full.variants
    assert full.steps == 5 and full.demos > BenchmarkSettings().demos


def test_benchmark_runs_on_the_experiment_runner(monkeypatch, tmp_path):
    """The bench is the experiment runner's quick cells: same results file, its own table."""
    from univlat.eval import experiment as E

    monkeypatch.setattr(E, "record_or_reuse", lambda data, *a: data)
    monkeypatch.setattr(E, "train_or_reuse", lambda cfg, inputs, run_dir, progress: run_dir)
    asked = []

    def evaluate(ckpt, out, settings, on_episode):
        asked.append((settings.traces, settings.trace_first, list(settings.seeds)))
        for seed in settings.seeds:
            on_episode({"seed": seed, "success": "univlat" in str(ckpt), "reason": "ok"})

    monkeypatch.setattr(E, "evaluate", evaluate)
    s = BenchmarkSettings(out_dir=tmp_path, variants=("no_tactile", "univlat"),
                          eval_episodes=3, progress=False)
    records = run_benchmark(s)
    # two rollouts per variant keep their skin trace, for the report's figures
    assert len(records) == 6 and asked[0] == (True, 2, [100000, 100001, 100002])
    table = (tmp_path / "results.md").read_text()
    assert "| Back-Tap Walking | 0 % (0/3) [0-56] | 100 % (3/3) [44-100] |" in table
    assert json.loads((tmp_path / "results.json").read_text())["settings"]["steps"] == 3600
    run_benchmark(s)  # resumes: nothing left to run
    assert len(asked) == 2


def test_resume_refuses_a_dataset_recorded_with_other_settings(tmp_path):
    data = tmp_path / "backtap"
    (data / "meta").mkdir(parents=True)
    with pytest.raises(ValueError, match="not recorded by"):
        check_recording(data, "backtap", 12)
    (data / "meta" / "sim_recording.json").write_text(json.dumps({"task": "backtap",
                                                                  "kept": 16}))
    check_recording(data, "backtap", 16)  # the same settings: reused
    with pytest.raises(ValueError, match=r"holds 16 demonstrations.*asks for 12"):
        check_recording(data, "backtap", 12)
    # another recording seed is another dataset (a file from before seeds were noted: 0)
    with pytest.raises(ValueError, match=r"from recording seed 0.*from seed 1"):
        check_recording(data, "backtap", 16, seed=1)
    (data / "meta" / "sim_recording.json").write_text(json.dumps({"task": "backtap",
                                                                  "kept": 16, "seed": 1}))
    check_recording(data, "backtap", 16, seed=1)
