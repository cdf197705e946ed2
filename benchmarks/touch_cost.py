"""The cost of touch, measured the same way for every backbone: the same policy as
`no_tactile` and as `univlat`, interleaved call by call (these machines are noisy), medians,
and the ratio side by side."""

from __future__ import annotations

import statistics
import time

import torch


def measure(policies: dict, one: dict, batch: dict, calls: int, steps: int
            ) -> dict[str, tuple[float, float]]:
    """{variant: (chunk latency ms at batch 1, training step ms)}: `predict_chunk` on `one`,
    then forward + backward + AdamW step on `batch`, two warm-up rounds each."""
    from univlat.train.trainer import parameter_groups

    chunk: dict[str, list[float]] = {v: [] for v in policies}
    step: dict[str, list[float]] = {v: [] for v in policies}
    opts = {v: torch.optim.AdamW(parameter_groups(p, 1e-5), lr=1e-4)
            for v, p in policies.items()}
    for k in range(calls + 2):
        for v, p in policies.items():
            p.eval()
            t0 = time.perf_counter()
            p.predict_chunk(one, generator=torch.Generator().manual_seed(k))
            if k >= 2:
                chunk[v].append(time.perf_counter() - t0)
    for k in range(steps + 2):
        for v, p in policies.items():
            p.train()
            t0 = time.perf_counter()
            out = p(batch)
            out["loss"].backward()
            opts[v].step()
            opts[v].zero_grad(set_to_none=True)
            if k >= 2:
                step[v].append(time.perf_counter() - t0)
    return {v: (statistics.median(chunk[v]) * 1e3, statistics.median(step[v]) * 1e3)
            for v in policies}


def table(title: str, med: dict[str, tuple[float, float]], batch: int) -> str:
    lines = [f"\n## {title}", f"| variant | chunk latency ms (batch 1) | train step ms (batch "
             f"{batch}) |", "|---|---:|---:|"]
    lines += [f"| {v} | {c:.1f} | {s:.1f} |" for v, (c, s) in med.items()]
    lines.append(f"| ratio univlat / no_tactile | {med['univlat'][0] / med['no_tactile'][0]:.3f} "
                 f"| {med['univlat'][1] / med['no_tactile'][1]:.3f} |")
    return "\n".join(lines)


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def chunk_latencies(policies: dict, make_batch, calls: int, device: torch.device
                    ) -> dict[str, float]:
    """{variant: median chunk latency ms at batch 1}, interleaved call by call, 3 warm-ups;
    `make_batch(variant)` gives each call a fresh batch."""
    lat: dict[str, list[float]] = {v: [] for v in policies}
    for k in range(calls + 3):
        for v, policy in policies.items():
            batch = make_batch(v)
            sync(device)
            t0 = time.perf_counter()
            policy.predict_chunk(batch)
            sync(device)
            if k >= 3:
                lat[v].append(time.perf_counter() - t0)
    return {v: statistics.median(x) * 1e3 for v, x in lat.items()}


def training_step_peak(policy, batch: dict, opt: torch.optim.Optimizer, device: torch.device
                       ) -> tuple[float | None, float]:
    """Two bf16-autocast training steps (forward, backward, optimiser); (peak CUDA GiB, or None
    off the GPU; the last loss)."""
    policy.train()
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    for _ in range(2):
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=device.type == "cuda"):
            loss = policy(batch)["loss"]
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
    sync(device)
    peak = torch.cuda.max_memory_allocated(device) / 2**30 if device.type == "cuda" else None
    return peak, float(loss.detach())


def report_training(policy, peak: float | None, loss: float, batch: int) -> None:
    if peak is not None:
        print(f"training step, batch {batch}: peak CUDA memory {peak:.1f} GiB")
    trainable = sum(p.numel() for p in policy.parameters() if p.requires_grad)
    print(f"trainable parameters {trainable / 1e9:.3f} B, loss {loss:.3f}")
