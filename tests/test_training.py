from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import tiny_config

from univlat.config import OptimConfig
from univlat.data.normalize import Normalizer
from univlat.data.synthetic import make_backtap_episodes
from univlat.data.windows import WindowDataset
from univlat.train.schedule import StepBatchSampler, lr_factor
from univlat.train.trainer import RunSettings, train_policy


def test_cosine_schedule_with_five_percent_warmup_matches_hand_values():
    cfg = OptimConfig(schedule="cosine", warmup_ratio=0.05)
    assert lr_factor(0, cfg, 100) == pytest.approx(1 / 6)  # 5 warmup steps
    assert lr_factor(4, cfg, 100) == pytest.approx(5 / 6)
    assert lr_factor(5, cfg, 100) == pytest.approx(1.0)
    half = 0.5 * (1 + math.cos(math.pi * 47 / 95))
    assert lr_factor(5 + 95 // 2, cfg, 100) == pytest.approx(half)
    assert lr_factor(100, cfg, 100) == pytest.approx(0.0)


def test_pi05_warmup_then_constant():
    cfg = OptimConfig(schedule="constant", warmup_steps=1000)
    assert lr_factor(499, cfg, 50_000) == pytest.approx(500 / 1001)
    assert lr_factor(1000, cfg, 50_000) == lr_factor(40_000, cfg, 50_000) == 1.0


def test_sampler_is_a_pure_function_of_step_and_rank():
    a = StepBatchSampler(10, 3, world=2, rank=0, seed=1)
    b = StepBatchSampler(10, 3, world=2, rank=1, seed=1)
    first = [a.batch(g) for g in range(5)]
    assert first == [StepBatchSampler(10, 3, world=2, rank=0, seed=1).batch(g) for g in range(5)]
    assert not set(a.batch(0)) & set(b.batch(0))  # ranks see disjoint samples
    it = iter(StepBatchSampler(10, 3, world=2, rank=0, seed=1, start=3))
    assert next(it) == first[3]


def _dataset():
    eps = make_backtap_episodes(2, seed=0, frames=60)
    norm = Normalizer.fit(eps)
    return WindowDataset(eps, normalizer=norm), norm


def _cfg(steps: int):
    return tiny_config("univlat", **{"optim.steps": steps, "optim.batch_size": 4,
                                     "optim.warmup_ratio": 0.25})


def _losses(run_dir: Path) -> dict[int, dict]:
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return {r["step"]: r for r in rows}


def test_resume_gives_the_same_next_loss_as_an_uninterrupted_run(tmp_path):
    ds, norm = _dataset()
    common = {"log_every": 1, "progress": False, "tensorboard": False}
    train_policy(_cfg(4), ds, norm, RunSettings(out_dir=tmp_path / "full", save_every=100,
                                                **common))
    # interrupted: stop after 2 of the 4 steps (same schedule), then resume
    cfg = _cfg(4)
    first = tmp_path / "split"
    import univlat.train.trainer as trainer

    class StopError(Exception):
        pass

    real_save = trainer.save_checkpoint

    def save_then_stop(*args, **kwargs):
        real_save(*args, **kwargs)
        raise StopError

    trainer.save_checkpoint = save_then_stop
    try:
        with pytest.raises(StopError):
            train_policy(cfg, ds, norm, RunSettings(out_dir=first, save_every=2, **common))
    finally:
        trainer.save_checkpoint = real_save
    assert (first / "checkpoint-0000002").is_dir()
    train_policy(_cfg(4), ds, norm, RunSettings(out_dir=first, save_every=100, resume=True,
                                                **common))
    full, split = _losses(tmp_path / "full"), _losses(first)
    for step in (3, 4):
        for key in ("loss", "loss_action", "loss_tactile", "loss_visual", "lr"):
            assert split[step][key] == pytest.approx(full[step][key], rel=1e-5, abs=1e-7), (
                step, key)


def test_training_reduces_the_action_loss(tmp_path):
    ds, norm = _dataset()
    cfg = tiny_config("tactile_no_pred", **{"optim.steps": 40, "optim.batch_size": 8,
                                            "optim.lr": 1e-3})
    train_policy(cfg, ds, norm, RunSettings(out_dir=tmp_path, log_every=1,
                                                      progress=False, tensorboard=False))
    rows = _losses(tmp_path)
    early = sum(rows[s]["loss_action"] for s in range(1, 6)) / 5
    late = sum(rows[s]["loss_action"] for s in range(36, 41)) / 5
    assert late < 0.8 * early
    ckpt = tmp_path / "checkpoint-0000040"
    assert json.loads((ckpt / "training_state" / "trainer_state.json").read_text())["step"] == 40
    assert (ckpt / "normalization.json").is_file() and (tmp_path / "latest").is_file()


@pytest.mark.slow
def test_two_cpu_processes_with_torchrun(tmp_path):
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
           "--master_port", "29517", "-m", "univlat.cli", "train", "--backbone", "toy",
           "--episodes", "2", "--frames", "60", "--steps", "3", "--batch-size", "4",
           "--log-every", "1", "--quiet", "--no-tensorboard", "--out", str(tmp_path / "run")]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    state = json.loads((tmp_path / "run" / "checkpoint-0000003" / "training_state" /
                        "trainer_state.json").read_text())
    assert state["world_size"] == 2
    assert (tmp_path / "run" / "checkpoint-0000003" / "training_state" / "rng_rank1.pt").is_file()
    assert len(_losses(tmp_path / "run")) == 3  # only the main process writes metrics


def _windows(run_dir, rank):
    rows = [json.loads(line) for line in
            (run_dir / f"windows_rank{rank}.jsonl").read_text().splitlines()]
    return {r["step"]: r["windows"] for r in rows}


@pytest.mark.slow
def test_two_processes_share_each_epoch_and_a_resume_keeps_the_order(tmp_path):
    """120 windows, 2 processes x 2 per step, stopped at step 15 and resumed: in 30 steps
    every window is read exactly once, in the order an uninterrupted run reads them."""
    def train(out, steps, *extra):
        cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
               "--master_port", "29518", "-m", "univlat.cli", "train", "--backbone", "toy",
               "--episodes", "2", "--frames", "60", "--steps", str(steps), "--batch-size", "4",
               "--log-windows", "--quiet", "--no-tensorboard", "--out", str(out), *extra]
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
        assert proc.returncode == 0, proc.stderr[-3000:]

    train(tmp_path / "run", 15)
    train(tmp_path / "run", 30, "--resume")
    ranks = [_windows(tmp_path / "run", r) for r in (0, 1)]
    assert sorted(ranks[0]) == sorted(ranks[1]) == list(range(1, 31))
    seen = [w for r in ranks for ws in r.values() for w in ws]
    # one epoch across the ranks and the resume: each window once (a resume that restarted
    # the order, or ranks that overlapped, would read some twice)
    assert sorted(seen) == list(range(120))
    for r in (0, 1):  # and exactly the sampler's batches, from step 1 to 30
        sampler = StepBatchSampler(120, 2, world=2, rank=r, seed=42)
        assert [ranks[r][s] for s in range(1, 31)] == [sampler.batch(g) for g in range(30)]


def test_cli_rejects_unknown_override_with_a_clear_message(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "univlat.cli", "train", "--backbone", "toy",
                           "--set", "head.nope=1", "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "unknown key 'nope'" in proc.stderr


def test_batch_size_must_divide_over_processes_and_accumulation(tmp_path):
    ds, norm = _dataset()
    cfg = tiny_config("no_tactile", **{"optim.batch_size": 5, "optim.grad_accum": 2})
    with pytest.raises(ValueError, match="batch_size=5 must be a multiple"):
        train_policy(cfg, ds, norm, RunSettings(out_dir=tmp_path, progress=False))


@pytest.mark.slow
@pytest.mark.heavy
def test_demo_touch_is_necessary_and_sufficient(tmp_path):
    """The main job's claim, at a small scale: without touch the policy guesses the command;
    with touch it follows it."""
    from univlat.demo import DemoSettings, run_demo

    rows = run_demo(DemoSettings(out_dir=tmp_path, variants=("no_tactile", "tactile_no_pred"),
                                 backbone="toy", train_episodes=12, eval_episodes=4,
                                 frames=200, steps=500, batch_size=16, progress=False))
    by = {r["variant"]: r for r in rows}
    assert by["no_tactile"]["instruction_acc"] <= by["no_tactile"]["majority_rate"] + 0.05
    assert by["tactile_no_pred"]["instruction_acc"] >= 0.9
    assert by["tactile_no_pred"]["action_mse"] < by["no_tactile"]["action_mse"]
    assert (tmp_path / "results.md").read_text().count("|") > 10


def test_gradient_accumulation_steps_the_optimiser_once_per_step(tmp_path):
    ds, norm = _dataset()
    cfg = tiny_config("univlat", **{"optim.steps": 3, "optim.batch_size": 8,
                                    "optim.grad_accum": 2})
    train_policy(cfg, ds, norm, RunSettings(out_dir=tmp_path, log_every=1, progress=False,
                                            tensorboard=False))
    opt = torch.load(tmp_path / "checkpoint-0000003" / "training_state" / "optimizer.pt",
                     weights_only=True)
    steps = {float(s["step"]) for s in opt["state"].values()}
    assert steps == {3.0}  # 6 micro-batches, 3 optimiser steps
    assert sorted(_losses(tmp_path)) == [1, 2, 3]


def test_step_timer_splits_step_time_from_data_wait_on_a_fake_clock():
    from univlat.train.trainer import StepTimer

    now = [10.0]
    timer = StepTimer(lambda: now[0])
    for wait, compute in ((0.5, 1.5), (0.1, 1.9)):
        timer.steps += 1
        start = timer.clock()
        now[0] += wait
        timer.data_s += timer.clock() - start
        now[0] += compute
    assert timer.lap() == pytest.approx({"time/step_s": 2.0, "time/data_s": 0.3})
    now[0] += 4.0
    timer.steps += 1
    assert timer.lap() == {"time/step_s": 4.0, "time/data_s": 0.0}  # a fresh interval
