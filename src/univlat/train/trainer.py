"""The training loop, on accelerate: the same code runs on one CPU, several GPUs or nodes
(`accelerate launch` / `torchrun`). Kept short enough to hold in one's head."""

from __future__ import annotations

import json
import logging
import random
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from accelerate import Accelerator
from accelerate.utils import gather_object, set_seed
from torch.utils.data import DataLoader
from tqdm.auto import tqdm

from univlat.config import PolicyConfig
from univlat.data.normalize import Normalizer
from univlat.data.windows import WindowDataset, collate_windows
from univlat.model.backbone import VisionLanguageBackbone
from univlat.model.policy import Policy, build_policy
from univlat.train.checkpoint import (
    STATE_DIR,
    latest_checkpoint,
    load_state,
    read_trainer_state,
    save_model_files,
    write_atomically,
    write_latest_pointer,
)
from univlat.train.metrics import MetricsWriter
from univlat.train.schedule import SegmentBatchSampler, StepBatchSampler, lr_factor

log = logging.getLogger(__name__)


@dataclass
class RunSettings:
    """How to run (the recipe itself is `PolicyConfig.optim`)."""

    out_dir: Path
    log_every: int = 10
    save_every: int = 1000
    keep_last: int = 2
    num_workers: int = 0
    precision: str = "auto"  # auto (bf16 where the GPU has it) | bf16 | fp32
    resume: bool = False
    progress: bool = True
    tensorboard: bool = True
    init_head: Path | None = None  # a released GR00T checkpoint whose action head to start from
    on_nonfinite: str = "stop"  # stop | skip: a NaN/Inf input, loss or gradient
    # each rank appends the windows of every micro-batch it reads to windows_rank<r>.jsonl:
    # which samples a step saw, across processes and resumes
    log_windows: bool = False


def _log_windows(path: Path, step: int, micro: int, batch: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a") as f:
        f.write(json.dumps({"step": step, "micro": micro,
                            "windows": [int(w) for w in batch["window"]]}) + "\n")


class NonFiniteTrainingError(ValueError):
    """Training met NaN or Inf; the message names the step and, for inputs, the dataset,
    episode, frame and key. No checkpoint was written from non-finite weights."""


def _mixed_precision(precision: str) -> str:
    if precision == "auto":
        return "bf16" if torch.cuda.is_available() and torch.cuda.is_bf16_supported() else "no"
    if precision not in ("bf16", "fp32"):
        raise ValueError(f"precision: expected auto, bf16 or fp32, got {precision!r}")
    return "no" if precision == "fp32" else "bf16"


def train_policy(cfg: PolicyConfig, dataset: WindowDataset, normalizer: Normalizer | None,
                 run: RunSettings, backbone: VisionLanguageBackbone | None = None,
                 model: Policy | None = None) -> tuple[Policy, dict[str, float]]:
    """Train (or resume) and return the unwrapped policy and the last logged metrics.
    `model`: an already built (and loaded) policy, e.g. on a GR00T N1.7 checkpoint."""
    opt_cfg = cfg.optim
    if run.on_nonfinite not in ("stop", "skip"):
        raise ValueError(f"on_nonfinite: expected 'stop' or 'skip', got {run.on_nonfinite!r}")
    accel = Accelerator(gradient_accumulation_steps=opt_cfg.grad_accum,
                        mixed_precision=_mixed_precision(run.precision),
                        cpu=not torch.cuda.is_available())
    world, rank = accel.num_processes, accel.process_index
    micro = opt_cfg.batch_size // (world * opt_cfg.grad_accum)
    if micro * world * opt_cfg.grad_accum != opt_cfg.batch_size or micro < 1:
        raise ValueError(f"optim.batch_size={opt_cfg.batch_size} must be a multiple of "
                         f"processes ({world}) x grad_accum ({opt_cfg.grad_accum})")
    set_seed(opt_cfg.seed)  # the same initial weights on every process
    if run.init_head is not None and cfg.head.kind != "dit_flow":
        raise ValueError(f"init_head: a released GR00T head fits the DiT flow head only, not "
                         f"head.kind={cfg.head.kind!r} (variant {cfg.variant!r})")
    if model is None:
        model = build_policy(cfg, backbone=backbone)
    if run.init_head is not None:
        from univlat.model.pretrained import load_gr00t_action_head

        report = load_gr00t_action_head(model, run.init_head)
        log.info("action head from %s: %d tensors", run.init_head, len(report.loaded))
    set_seed(opt_cfg.seed, device_specific=True)  # then different noise and flow times per rank
    optimizer = torch.optim.AdamW(parameter_groups(model, opt_cfg.weight_decay,
                                                   opt_cfg.decay_norms_and_biases),
                                  lr=opt_cfg.lr, betas=tuple(opt_cfg.betas))
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: lr_factor(s, opt_cfg, opt_cfg.steps))
    out_dir = Path(run.out_dir)
    start = 0
    if run.resume:
        ckpt = latest_checkpoint(out_dir)
        if ckpt is None:
            log.warning("--resume: no checkpoint in %s, starting from scratch", out_dir)
        else:
            start = _restore(ckpt, model, optimizer, scheduler, rank)
            log.info("resumed from %s at step %d", ckpt, start)
    model, optimizer = accel.prepare(model, optimizer)
    policy: Policy = accel.unwrap_model(model)

    if getattr(dataset, "plan", None) is not None:  # streamed frames: segment-local batches
        sampler = SegmentBatchSampler(dataset.plan, micro, world, rank, opt_cfg.seed,
                                      start=start * opt_cfg.grad_accum,
                                      workers=run.num_workers, resident=dataset.resident)
    else:
        sampler = StepBatchSampler(len(dataset), micro, world, rank, opt_cfg.seed,
                                   start=start * opt_cfg.grad_accum)
    loader = DataLoader(dataset, batch_sampler=sampler, collate_fn=collate_windows,
                        num_workers=run.num_workers, persistent_workers=run.num_workers > 0,
                        generator=torch.Generator().manual_seed(opt_cfg.seed))  # not the global RNG
    batches = iter(loader)
    if accel.is_main_process:
        out_dir.mkdir(parents=True, exist_ok=True)
        remove_stale_temporaries(out_dir)
        cfg.save(out_dir / "config.json")
    writer = MetricsWriter(out_dir, enabled=accel.is_main_process, tensorboard=run.tensorboard,
                           start_step=start)
    bar = tqdm(range(start, opt_cfg.steps), initial=start, total=opt_cfg.steps,
               disable=not (run.progress and accel.is_main_process), desc=f"train {cfg.variant}")
    last: dict[str, float] = {}
    skipped = 0
    timer = StepTimer(time.perf_counter)
    model.train()
    for step in bar:
        timer.steps += 1
        log_now = (step + 1) % run.log_every == 0 or step + 1 == opt_cfg.steps
        sums: dict[str, torch.Tensor] = {}
        step_ok, grad_norm = True, torch.tensor(0.0)
        for micro_i in range(opt_cfg.grad_accum):
            waited = timer.clock()
            batch = next(batches)
            timer.data_s += timer.clock() - waited
            if run.log_windows:
                _log_windows(out_dir / f"windows_rank{rank}.jsonl", step + 1, micro_i, batch)
            found = _non_finite_inputs(dataset, batch)
            bad_input = _any_rank(accel, bool(found))  # every rank decides alike
            if bad_input:
                message = _nonfinite_message(step + 1, found)
                if run.on_nonfinite == "stop":
                    raise NonFiniteTrainingError(
                        f"{message}; --on-nonfinite skip skips such steps instead")
                log.warning("%s; the step is skipped", message)
                step_ok = False
            # always enter accumulate(): it counts micro-steps to know when to synchronise
            with accel.accumulate(model), accel.autocast():
                out = {}
                if not bad_input:
                    out = model(batch, monitors=log_now and micro_i == opt_cfg.grad_accum - 1)
                    accel.backward(out["loss"])
                if accel.sync_gradients:
                    if step_ok:
                        grad_norm = accel.clip_grad_norm_(policy.trainable_parameters(),
                                                          opt_cfg.grad_clip)
                        step_ok = _gradient_ok(grad_norm, out, step + 1, run.on_nonfinite)
                    if step_ok:
                        optimizer.step()
                    optimizer.zero_grad(set_to_none=True)
            for k, v in out.items():
                sums[k] = sums.get(k, 0.0) + v.detach().float() / (
                    1 if k.startswith("monitor/") else opt_cfg.grad_accum)
        if not step_ok:
            optimizer.zero_grad(set_to_none=True)
            skipped += 1
        scheduler.step()
        if step_ok:
            policy.update_teachers()  # once per optimiser step, after it
        if log_now:
            sums.update(policy.teacher_distances())
            sums["grad_norm"] = torch.as_tensor(grad_norm).float()
            sums["skipped_steps"] = torch.tensor(float(skipped))
            keys = sorted(sums)
            values = accel.reduce(torch.stack([sums[k].to(accel.device) for k in keys]), "mean")
            last = {k: float(v) for k, v in zip(keys, values.tolist(), strict=True)}
            last["lr"] = scheduler.get_last_lr()[0]
            last.update(timer.lap())  # this process's: seconds per step, and waiting for data
            writer.write(step + 1, last)
            if "loss" in last:
                bar.set_postfix(loss=f"{last['loss']:.4f}", act=f"{last['loss_action']:.4f}")
        if (step + 1) % run.save_every == 0 or step + 1 == opt_cfg.steps:
            save_checkpoint(out_dir, step + 1, policy, optimizer, scheduler, normalizer, accel,
                            run.keep_last)
    writer.close()
    accel.wait_for_everyone()
    return policy, last


@dataclass
class StepTimer:
    """Where the steps since the last log went: `time/step_s` per step, of which
    `time/data_s` waiting for the next batch (LeRobot logs the same pair)."""

    clock: Callable[[], float]
    data_s: float = 0.0
    steps: int = 0
    start: float | None = None

    def __post_init__(self) -> None:
        self.start = self.clock()

    def lap(self) -> dict[str, float]:
        now = self.clock()
        n = max(1, self.steps)
        out = {"time/step_s": (now - self.start) / n, "time/data_s": self.data_s / n}
        self.start, self.data_s, self.steps = now, 0.0, 0
        return out


def parameter_groups(model: torch.nn.Module, weight_decay: float, decay_all: bool = False
                     ) -> list[dict]:
    """AdamW groups as upstream's trainer makes them: weight decay on every trainable parameter
    except biases (a name containing "bias") and LayerNorm/RMSNorm parameters. GR00T's
    per-embodiment `W` and `b` are decayed (`b` is not called bias). `decay_all` decays all."""
    trainable = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    if decay_all:
        return [{"params": [p for _, p in trainable], "weight_decay": weight_decay}]
    norm_owned = {id(p) for m in model.modules() if isinstance(m, torch.nn.LayerNorm |
                                                               torch.nn.RMSNorm)
                  for p in m.parameters(recurse=False)}
    decay = [p for n, p in trainable if "bias" not in n and id(p) not in norm_owned]
    rest = [p for n, p in trainable if "bias" in n or id(p) in norm_owned]
    return [{"params": decay, "weight_decay": weight_decay},
            {"params": rest, "weight_decay": 0.0}]


def _non_finite_inputs(dataset: WindowDataset, batch: dict) -> list[str]:
    if isinstance(dataset, WindowDataset):
        return dataset.non_finite(batch)
    return [f"batch key {k!r}" for k, v in batch.items() if isinstance(v, torch.Tensor)
            and v.is_floating_point() and not bool(torch.isfinite(v).all())]


def _gradient_ok(grad_norm, out: dict, step: int, on_nonfinite: str) -> bool:
    """False (or NonFiniteTrainingError) for a non-finite gradient norm; the norm is global
    after the all-reduce, so every rank decides alike."""
    if bool(torch.isfinite(torch.as_tensor(grad_norm))):
        return True
    loss = float(out["loss"].detach()) if "loss" in out else float("nan")
    message = (f"step {step}: non-finite gradient norm {float(grad_norm)} (loss {loss}) with "
               "finite inputs; the weights were not updated (lower --lr or check the scale "
               "of the data)")
    if on_nonfinite == "stop":
        raise NonFiniteTrainingError(message)
    log.warning("%s; the step is skipped", message)
    return False


def _any_rank(accel: Accelerator, flag: bool) -> bool:
    """True on every process when `flag` is True on any (a no-op on one process)."""
    if accel.num_processes == 1:
        return flag
    return bool(accel.reduce(torch.tensor([float(flag)], device=accel.device), "sum") > 0)


def _nonfinite_message(step: int, found: list[str]) -> str:
    where = "; ".join(found) if found else "on another process (see its log)"
    return (f"step {step}: NaN or Inf in the training inputs: {where}. Run `univlat data "
            "validate` on the dataset")


def remove_stale_temporaries(out_dir: Path) -> None:
    """Half-written checkpoints a killed run left (`.tmp-*`, `.old-*`): never a checkpoint."""
    for stale in [*out_dir.glob(".tmp-checkpoint-*"), *out_dir.glob(".old-checkpoint-*")]:
        log.info("removing %s, left by an interrupted save", stale)
        shutil.rmtree(stale, ignore_errors=True)


def _rng_state() -> dict:
    state = {"torch": torch.get_rng_state(), "python": random.getstate(),
             "numpy": np.random.get_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _jsonable_rng(state: dict) -> dict:
    np_state = state["numpy"]
    return {"python": [state["python"][0], list(state["python"][1]), state["python"][2]],
            "numpy": [np_state[0], np_state[1].tolist(), *np_state[2:]]}


def save_checkpoint(out_dir: Path, step: int, policy: Policy, optimizer, scheduler,
                    normalizer: Normalizer | None, accel: Accelerator, keep_last: int) -> Path:
    rng_all = gather_object([_rng_state()])  # one entry per process
    bad = [k for k, v in policy.checkpoint_state_dict().items()
           if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:  # never write it, so it can never displace a good one
        raise NonFiniteTrainingError(f"step {step}: refusing to save a checkpoint with "
                                     f"non-finite weights ({len(bad)} tensors, e.g. {bad[:3]}); "
                                     f"the last good checkpoint in {out_dir} is kept")
    name = f"checkpoint-{step:07d}"
    final = out_dir / name
    if accel.is_main_process:
        def fill(d: Path) -> None:
            save_model_files(d, policy, normalizer)
            s = d / STATE_DIR
            s.mkdir()
            torch.save(optimizer.state_dict(), s / "optimizer.pt")
            torch.save(scheduler.state_dict(), s / "scheduler.pt")
            for r, st in enumerate(rng_all):
                torch.save({"torch": st["torch"], **({"cuda": st["cuda"]} if "cuda" in st else {})},
                           s / f"rng_rank{r}.pt")
                (s / f"rng_rank{r}.json").write_text(json.dumps(_jsonable_rng(st)))
            (s / "trainer_state.json").write_text(json.dumps(
                {"step": step, "world_size": len(rng_all), "variant": policy.cfg.variant}))
        write_atomically(final, fill)
        write_latest_pointer(out_dir, name)
        old = sorted(out_dir.glob("checkpoint-*"))[:-keep_last] if keep_last > 0 else []
        for p in old:
            shutil.rmtree(p, ignore_errors=True)
    accel.wait_for_everyone()
    return final


def _restore(ckpt: Path, model: Policy, optimizer, scheduler, rank: int) -> int:
    from univlat.model.checkpoint_io import read_policy_weights

    state = read_trainer_state(ckpt)
    load_state(model, read_policy_weights(model, ckpt), str(ckpt))
    s = ckpt / STATE_DIR
    optimizer.load_state_dict(torch.load(s / "optimizer.pt", weights_only=True))
    scheduler.load_state_dict(torch.load(s / "scheduler.pt", weights_only=True))
    rng_file = s / f"rng_rank{rank}.pt"
    if rng_file.is_file():
        rng = torch.load(rng_file, weights_only=True)
        torch.set_rng_state(rng["torch"])
        if "cuda" in rng and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(rng["cuda"])
        extra = json.loads((s / f"rng_rank{rank}.json").read_text())
        random.setstate((extra["python"][0], tuple(extra["python"][1]), extra["python"][2]))
        n = extra["numpy"]
        np.random.set_state((n[0], np.array(n[1], dtype=np.uint32), *n[2:]))
    else:
        log.warning("%s: no RNG state for rank %d (world size changed?)", ckpt, rank)
    return int(state["step"])
