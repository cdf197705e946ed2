"""The benchmark's table and settings (the end-to-end run is the README's main job)."""

from __future__ import annotations

import json

import pytest

from univlat.sim.benchmark import (
    ALL_TASKS,
    BenchmarkSettings,
    check_recording,
    format_success_table,
)


def _row(task, variant, successes, episodes, stage=None):
    return {"task": task, "variant": variant, "successes": successes, "episodes": episodes,
            "success_rate": successes / episodes,
            "stage_score": 100 * successes / episodes if stage is None else stage}


def test_success_table_rows_columns_average_and_stage_score():
    rows = [_row("backtap", "no_tactile", 0, 10), _row("backtap", "univlat", 9, 10),
            _row("cleanup", "no_tactile", 1, 10, stage=33.3),
            _row("cleanup", "univlat", 5, 10, stage=70.0)]
    lines = format_success_table(rows).splitlines()
    assert lines[0] == "| Task | No Tactile | Uni-VLaT |"
    assert lines[2] == "| Back-Tap Walking | 0 % (0/10) | 90 % (9/10) |"
    assert lines[3] == ("| Composed Cleanup | 10 % (1/10), stage 33.3 | "
                        "50 % (5/10), stage 70.0 |")
    assert lines[4] == "| **Average** | 5.0 % | 70.0 % |"


def test_full_settings_cover_every_task_and_keep_overrides():
    full = BenchmarkSettings.full(steps=5)
    assert full.tasks == ALL_TASKS and "tactile_pred" in full.variants
    assert full.steps == 5 and full.demos > BenchmarkSettings().demos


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
