"""The experiment runner resumes without repeating finished rollouts (and trains once)."""

from __future__ import annotations

import pytest

from univlat.eval import experiment as E


class InterruptedRunError(RuntimeError):
    pass


@pytest.fixture
def fake_pipeline(monkeypatch, tmp_path):
    """Record, encode and train are stubbed (their own tests cover them); evaluate is a fake
    that reports each episode through the runner's callback, and can be interrupted."""
    calls = {"record": 0, "encode": 0, "train": [], "eval": [], "stop_after": None}

    def record(data, task, demos, workers, progress):
        calls["record"] += 1
        return data

    def inputs(paths, cfg, layout, encoder, **kw):
        calls["encode"] += 1
        return ["episodes"], "normaliser"

    def train(cfg, inputs_, run_dir, progress):
        inputs_()
        calls["train"].append(str(run_dir))
        return run_dir / "checkpoint"

    def evaluate(ckpt, out, settings, on_episode):
        calls["eval"].append(list(settings.seeds))
        for seed in settings.seeds:
            if calls["stop_after"] is not None and len(calls["done"]) >= calls["stop_after"]:
                raise InterruptedRunError
            on_episode({"seed": seed, "success": seed % 2 == 0, "stages": {}, "reason": "ok",
                        "stage_score": float(seed % 2 == 0), "wall_seconds": 1.0,
                        "chunks": 3, "chunks_rejected": 0})
            calls["done"].append(seed)
        return {}

    calls["done"] = []
    monkeypatch.setattr(E, "record_or_reuse", record)
    monkeypatch.setattr(E, "lerobot_training_inputs", inputs)
    monkeypatch.setattr(E, "build_backbone", lambda *a, **k: None)
    monkeypatch.setattr(E, "train_or_reuse", train)
    monkeypatch.setattr(E, "evaluate", evaluate)
    return calls


def test_runner_resumes_where_it_stopped(fake_pipeline, tmp_path):
    s = E.ExperimentSettings.quick(variants=("no_tactile", "univlat"), episodes=5,
                                   out_dir=tmp_path, progress=False)
    fake_pipeline["stop_after"] = 7  # all of no_tactile, two of univlat, then a crash
    with pytest.raises(InterruptedRunError):
        E.run_experiment(s)
    log = E.ResultsLog(tmp_path / "results.jsonl")
    assert len(log.read()) == 7
    fake_pipeline["stop_after"] = None
    fake_pipeline["eval"].clear()
    E.run_experiment(s)
    # only univlat's last three episodes ran again; no_tactile was skipped entirely
    assert fake_pipeline["eval"] == [[100002, 100003, 100004]]
    records = log.read()
    assert len(records) == 10 and len({(r["variant"], r["episode"]) for r in records}) == 10
    r = next(r for r in records if r["variant"] == "univlat" and r["episode"] == 100004)
    assert r["task"] == "backtap" and r["seed"] == 42 and r["backbone"] == "embedded"
    assert r["chunks"] == 3 and r["success"] is True
    # a third run finds nothing to do and touches neither data nor training
    fake_pipeline["eval"].clear()
    before = (fake_pipeline["record"], len(fake_pipeline["train"]))
    E.run_experiment(s)
    assert fake_pipeline["eval"] == [] and (fake_pipeline["record"],
                                            len(fake_pipeline["train"])) == before


def test_full_profile_is_the_paper_matrix():
    s = E.ExperimentSettings.full(baseline=False)
    main = [c for c in s.cells if c.variant in E.MAIN_VARIANTS]
    abl = [c for c in s.cells if c.variant not in E.MAIN_VARIANTS]
    assert len(main) == 5 * 4 and all(c.episodes == 20 for c in main)
    assert {c.task for c in abl} == {"sweeping", "backtap"} and len(abl) == 2 * 3
    assert all(c.episodes == 10 for c in abl) and s.demos == 50
