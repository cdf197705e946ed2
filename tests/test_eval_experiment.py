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

    def record(data, task, demos, workers, progress, seed=0, dart_noise=0.0):
        calls["record"] += 1
        calls.setdefault("dart", {})[task] = dart_noise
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


def test_bases_fine_tune_every_variant_on_each_backbone(monkeypatch, tmp_path):
    """`experiment --base GR00T --base PI05`: each variant is fine-tuned on each checkpoint
    for real (tiny ones, one step), the baseline once on its own encoder, the rollouts
    recorded by backbone, and the report draws the cross-backbone figure."""
    pytest.importorskip("transformers")
    from univlat.data.report import episodes_to_lerobot
    from univlat.data.synthetic import make_backtap_episodes
    from univlat.eval.report import write_report
    from univlat.model.gr00t.tiny import make_tiny_gr00t
    from univlat.model.pi05.tiny import make_tiny_pi05
    from univlat.serve.service import PolicyService
    from univlat.tactile.layout import jq_garment

    bases = (make_tiny_gr00t(tmp_path / "gr00t"), make_tiny_pi05(tmp_path / "pi05", "openpi"))
    data = episodes_to_lerobot(make_backtap_episodes(2, seed=1, frames=60), tmp_path / "data",
                               jq_garment(), codec="libx264")
    served, scratch = [], []
    monkeypatch.setattr(E, "record_or_reuse", lambda *a: data)
    monkeypatch.setattr(E, "train_or_reuse", lambda cfg, inputs, run_dir, progress:
                        scratch.append(cfg.variant) or run_dir / "checkpoint")

    def evaluate(ckpt, out, settings, on_episode):  # the checkpoint must load for serving
        if "diffusion_policy" not in ckpt:
            served.append(PolicyService.from_checkpoint(ckpt).spec.views)
        for seed in settings.seeds:
            on_episode({"seed": seed, "success": seed % 2 == 0, "stages": {}, "reason": "ok"})

    monkeypatch.setattr(E, "evaluate", evaluate)
    s = E.ExperimentSettings.quick(variants=("no_tactile", "univlat", "diffusion_policy"),
                                   episodes=2, out_dir=tmp_path / "exp", steps=1, batch_size=2,
                                   lr=1e-4, bases=bases, progress=False, traces=False)
    records = E.run_experiment(s).read()
    got = {(r["backbone"], r["variant"]) for r in records}
    assert got == {("gr00t_n17", "no_tactile"), ("gr00t_n17", "univlat"), ("pi05", "no_tactile"),
                   ("pi05", "univlat"), ("scratch", "diffusion_policy")}
    assert len(records) == 5 * 2 and scratch == ["diffusion_policy"]
    assert served == [("ego_view_left", "ego_view_right")] * 4
    for backbone in ("gr00t_n17", "pi05"):
        ckpt = tmp_path / "exp" / "runs" / "backtap" / backbone / "univlat" / "seed42" / \
            "checkpoint-0000001"
        assert (ckpt / "model.safetensors").exists()
    report = write_report([s.out_dir / "results.jsonl"], tmp_path / "report")
    assert (tmp_path / "report" / "cross_backbone.png").exists()
    assert "## Success rates (pi05 backbone)" in report.read_text()
    # a second run finds every rollout recorded: nothing is trained or loaded again
    served.clear()
    E.run_experiment(s)
    assert served == [] and scratch == ["diffusion_policy"]


def test_two_bases_of_one_kind_are_refused(tmp_path):
    pytest.importorskip("transformers")
    from univlat.config import ConfigError
    from univlat.model.pi05.tiny import make_tiny_pi05

    bases = (make_tiny_pi05(tmp_path / "a", "openpi"), make_tiny_pi05(tmp_path / "b", "lerobot"))
    with pytest.raises(ConfigError, match="one checkpoint per backbone"):
        E.run_experiment(E.ExperimentSettings.quick(bases=bases, out_dir=tmp_path / "exp"))


def test_medium_profile_is_all_tasks_with_a_spread_and_the_ablations():
    s = E.ExperimentSettings.medium()
    main = [c for c in s.cells if c.variant in E.MAIN_VARIANTS and c.seed == 42]
    spread = [c for c in s.cells if c.seed == 43]
    abl = [c for c in s.cells if c.variant not in E.MAIN_VARIANTS]
    assert len(main) == 5 * 4 and {c.task for c in main} == set(E.ALL_TASKS)
    assert {c.task for c in spread} == {"backtap", "basket", "hugging"} and len(spread) == 3 * 4
    assert {c.task for c in abl} == {"sweeping", "backtap"} and len(abl) == 2 * 3
    assert len(s.cells) == 38 and all(c.episodes == 10 for c in s.cells)
    assert (s.demos, s.batch_size) == (20, 16)
    assert {t: s.steps_for(t) for t in E.ALL_TASKS} == {
        "backtap": 3600, "basket": 7200, "hugging": 7200, "sweeping": 14400, "cleanup": 14400}
    # an interrupted run has the whole main table before any spread or ablation cell
    assert s.cells[:20] == tuple(main)


def test_cells_run_in_their_order_and_each_task_trains_its_own_length(fake_pipeline, tmp_path,
                                                                      monkeypatch):
    steps = []
    train = E.train_or_reuse
    monkeypatch.setattr(E, "train_or_reuse", lambda cfg, *a: steps.append(
        (cfg.variant, cfg.optim.steps)) or train(cfg, *a))
    s = E.ExperimentSettings.medium(tasks=("backtap", "basket"), episodes=1, out_dir=tmp_path,
                                    progress=False, traces=False)
    E.run_experiment(s)
    trained = [run.split(str(tmp_path))[1] for run in fake_pipeline["train"]]
    # the main cells of both tasks come first, then the spread, then the ablations
    assert [r.split("/")[2] for r in trained[:8]] == ["backtap"] * 4 + ["basket"] * 4
    assert all(r.endswith("seed43") for r in trained[8:16])
    assert [r.split("/")[2] for r in trained[8:16]] == ["backtap"] * 4 + ["basket"] * 4
    assert not any(r.endswith("seed43") for r in trained[16:])  # Back-Tap's ablations
    assert [n for v, n in steps if v == "univlat"] == [3600, 7200, 3600, 7200]


def test_sweeping_hugging_and_cleanup_are_recorded_with_dart_in_the_medium_and_full_profiles(
        fake_pipeline, tmp_path):
    """Sweeping's, Hugging's and Cleanup's demonstrations carry recovery labels (BENCHMARKS.md,
    "Why Sweeping fails at the medium scale", "Cleanup on DART demonstrations", "Hugging on
    recovery demonstrations"); the other tasks' plain ones; --dart-noise sets every task's."""
    dart = ("sweeping", "cleanup", "hugging")
    for make in (E.ExperimentSettings.medium, E.ExperimentSettings.full):
        s = make()
        assert {t: s.dart_for(t) for t in dart} == {"sweeping": 0.02, "cleanup": 0.02,
                                                    "hugging": 0.1}
        assert {t: s.dart_for(t) for t in E.ALL_TASKS if t not in dart} == dict.fromkeys(
            (t for t in E.ALL_TASKS if t not in dart), 0.0)
    assert {E.ExperimentSettings.quick().dart_for(t) for t in dart} == {0.0}
    every = E.ExperimentSettings.medium(dart_noise=0.01, task_dart={})
    assert {every.dart_for(t) for t in E.ALL_TASKS} == {0.01}
    s = E.ExperimentSettings.medium(tasks=("backtap", "sweeping"), episodes=1, out_dir=tmp_path,
                                    progress=False, traces=False)
    s.cells = tuple(c for c in s.cells if c.variant == "no_tactile" and c.seed == 42)
    E.run_experiment(s)
    assert fake_pipeline["dart"] == {"backtap": 0.0, "sweeping": 0.02}


def test_dart_noise_on_the_command_line_is_every_tasks():
    import argparse

    from univlat.cli_eval import add_eval_commands, experiment_settings

    parser = argparse.ArgumentParser()
    add_eval_commands(parser.add_subparsers(), ("no_tactile", "univlat"))
    plain = experiment_settings(parser.parse_args(["experiment", "--profile", "medium"]))
    assert plain.dart_for("sweeping") == plain.dart_for("cleanup") == 0.02
    assert plain.dart_for("basket") == 0.0
    args = parser.parse_args(["experiment", "--profile", "medium", "--dart-noise", "0.01"])
    assert {experiment_settings(args).dart_for(t) for t in E.ALL_TASKS} == {0.01}
    assert plain.deadband == 2.0
    args = parser.parse_args(["experiment", "--tasks", "sweeping", "--deadband", "4"])
    assert experiment_settings(args).deadband == 4.0


def test_stage_timings_survive_a_resume(fake_pipeline, tmp_path):
    import json

    s = E.ExperimentSettings.quick(variants=("no_tactile", "univlat"), episodes=3,
                                   out_dir=tmp_path, progress=False)
    fake_pipeline["stop_after"] = 4  # no_tactile done, univlat interrupted in its rollouts
    with pytest.raises(InterruptedRunError):
        E.run_experiment(s)
    first = json.loads((tmp_path / "timings.json").read_text())
    assert "backtap/embedded/no_tactile/seed42/eval" in first
    assert "backtap/embedded/univlat/seed42/train" in first and "total" not in first
    fake_pipeline["stop_after"] = None
    assert "backtap/embedded/load+encode" in first
    first["backtap/embedded/load+encode"] = 100.0  # an interrupted session's long encode
    (tmp_path / "timings.json").write_text(json.dumps(first))
    s2 = E.ExperimentSettings.quick(variants=("no_tactile", "univlat"), episodes=3,
                                    out_dir=tmp_path, progress=False)
    E.run_experiment(s2)
    second = json.loads((tmp_path / "timings.json").read_text())
    assert second["backtap/embedded/load+encode"] >= 100.0  # encoding again adds, as the rest
    assert second["backtap/embedded/no_tactile/seed42/eval"] == \
        first["backtap/embedded/no_tactile/seed42/eval"]  # not rerun: kept, not lost
    assert "backtap/embedded/univlat/seed42/eval" in second and "total" in second
    assert second["backtap/embedded/univlat/seed42/train"] >= \
        first["backtap/embedded/univlat/seed42/train"]  # the resumed part adds to the first


def test_an_interrupted_training_run_resumes_from_its_last_checkpoint(monkeypatch, tmp_path):
    from univlat.config import make_config

    seen = []
    monkeypatch.setattr(E, "train_policy", lambda cfg, ds, norm, run: seen.append(run))
    monkeypatch.setattr(E, "WindowDataset", lambda *a, **k: None)
    cfg = make_config("tiny", "univlat", **{"optim.steps": 3600})
    E.train_or_reuse(cfg, lambda: ([], None), tmp_path, False)
    assert seen[-1].save_every == 600 and seen[-1].keep_last == 1 and not seen[-1].resume
    from univlat.model.checkpoint_io import WEIGHTS

    (tmp_path / "checkpoint-0001200").mkdir()  # the run stopped after its second save
    (tmp_path / "checkpoint-0001200" / WEIGHTS).write_bytes(b"")
    E.train_or_reuse(cfg, lambda: ([], None), tmp_path, False)
    assert seen[-1].resume
    (tmp_path / "checkpoint-0003600").mkdir()  # finished: reused, nothing trains
    E.train_or_reuse(cfg, lambda: ([], None), tmp_path, False)
    assert len(seen) == 2


def test_the_progress_line_says_what_remains_and_when_it_ends():
    eta = E.Eta(["a", "b", "c", "d"])
    eta.t0 = 1000.0
    assert eta.finish("backtap/embedded/no_tactile/seed42", now=1300.0) == (
        "experiment: 1/4 cells done (backtap/embedded/no_tactile/seed42); 3 left, ETA 15 min")
    eta.finish("x", now=1600.0)
    eta.finish("y", now=1900.0)
    assert eta.finish("z", now=5000.0) == "experiment: all 4 cells done in 1 h 07 min"


def test_a_task_with_its_own_chunk_length_trains_the_stand_in_at_it(fake_pipeline, tmp_path,
                                                                    monkeypatch):
    """Hugging's chunk (`Task.action_horizon`, 8) is what its cells train at; Back-Tap, which
    sets none, keeps the preset's 40."""
    horizons = {}
    train = E.train_or_reuse

    def train_noting_the_horizon(cfg, inputs, run_dir, progress):
        horizons[run_dir.parts[-3]] = cfg.head.action_horizon  # runs/TASK/VARIANT/seedS
        return train(cfg, inputs, run_dir, progress)

    monkeypatch.setattr(E, "train_or_reuse", train_noting_the_horizon)
    s = E.ExperimentSettings.quick(tasks=("backtap", "hugging"), variants=("tactile_no_pred",),
                                   episodes=1, out_dir=tmp_path, progress=False, traces=False)
    E.run_experiment(s)
    assert horizons == {"backtap": 40, "hugging": 8}
    assert E.task_chunk_overrides("hugging") == {"head.action_horizon": 8}
    assert E.task_chunk_overrides("sweeping") == {}


def test_the_skin_deadband_is_the_experiments_and_a_run_of_another_is_not_reused(
        fake_pipeline, monkeypatch, tmp_path):
    """`deadband` reaches the training inputs (the paper's 2 counts by default); a run dir
    whose checkpoint was preprocessed with another deadband is refused, naming both, rather
    than resumed or reused with features it was not trained on."""
    import json

    seen = []
    inputs = E.lerobot_training_inputs
    monkeypatch.setattr(E, "lerobot_training_inputs",
                        lambda *a, **kw: seen.append(kw["deadband"]) or inputs(*a, **kw))
    s = E.ExperimentSettings.quick(variants=("tactile_no_pred",), episodes=1, out_dir=tmp_path,
                                   progress=False, traces=False)
    assert s.deadband == 2.0
    s = E.ExperimentSettings.quick(variants=("tactile_no_pred",), episodes=1, out_dir=tmp_path,
                                   progress=False, traces=False, deadband=4.0)
    E.run_experiment(s)
    assert seen == [4.0]

    run = tmp_path / "other" / "checkpoint-0000600"
    run.mkdir(parents=True)
    (run / "normalization.json").write_text(json.dumps(
        {"extras": {"tactile_preprocessor": {"deadband": 2.0}}}))
    E.check_run_deadband(run.parent, 2.0)  # the same: reused
    E.check_run_deadband(tmp_path / "fresh", 4.0)  # nothing there yet
    with pytest.raises(E.ConfigError, match=r"deadband.*2\.0.*4\.0"):
        E.check_run_deadband(run.parent, 4.0)
