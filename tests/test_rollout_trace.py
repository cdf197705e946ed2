"""The rollout trace file: one format for the evaluator's writer and the analyses' readers."""

from __future__ import annotations

import numpy as np
import pytest

from univlat.data.rollout_trace import read_rollout, write_rollout


def test_the_drift_arrays_travel_with_the_skin(tmp_path):
    time = np.arange(6) / 100
    skin = {"torso": np.full((6, 112), 7, np.uint8)}
    state = np.arange(3 * 46, dtype=np.float32).reshape(3, 46)
    path = write_rollout(tmp_path / "episode_5.npz", time, skin, [[0.03, "press"]], task="backtap",
                         extra={"state": state, "base_pose": None})
    rec = read_rollout(path)
    assert rec.label == "episode_5" and rec.events == [(0.03, "press")]
    np.testing.assert_array_equal(rec.frames["torso"], skin["torso"])
    with np.load(path) as z:
        np.testing.assert_array_equal(z["state"], state)
        assert "base_pose" not in z.files and str(z["task"]) == "backtap"
    assert not list(tmp_path.glob(".*tmp*"))


def test_bad_traces_are_refused_by_name(tmp_path):
    time = np.arange(6) / 100
    with pytest.raises(ValueError, match=r"frames\['torso'\]: expected shape \(6, C\)"):
        write_rollout(tmp_path / "a.npz", time, {"torso": np.zeros((5, 112))})
    with pytest.raises(KeyError, match="unknown array 'pose'"):
        write_rollout(tmp_path / "b.npz", time, {"torso": np.zeros((6, 112))},
                      extra={"pose": np.zeros(3)})
    assert not list(tmp_path.iterdir())
