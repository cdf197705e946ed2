"""pi0.5 on the CPU: load memory at full size, and touch at tiny width (tactile vs not).

1. Load memory. A random checkpoint at `lerobot/pi05_base`'s size and layout (Gemma 2B +
   300M, SigLIP so400m/14; bf16, one model.safetensors; `univlat.model.pi05.tiny.
   write_random_release`) loaded as univlat with the G1's interface in a fresh process, for
   serving (stored dtypes) and for training (fp32 master weights for the expert, the frozen
   VLM in bf16); see `load_memory.py` for what is measured.
2. Touch at tiny width. The tiny pi0.5 checkpoint (`checkpoint make-tiny --kind pi05`:
   SigLIP 2 x 48 at 56 px, Gemma 2 x 64 prefix, 2 x 48 expert) fine-tuned with the G1's
   interface (46-dim state, 40 x 64 motion tokens) as `no_tactile` and as `univlat` (8
   tactile tokens + 1 proprio token in the suffix, the predictors and EMA teachers in
   training), interleaved call by call, medians:

- chunk latency: `predict_chunk` at batch 1 (10 Euler steps, the prefix's keys and values
  computed once);
- training step: forward, backward, AdamW at batch 8.

usage: python benchmarks/bench_pi05.py [--checkpoint FULL_SIZE_DIR] [--skip-full]
                                       [--calls 20] [--steps 10]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import torch
from touch_cost import measure, table


def _batch(B: int, rng: np.random.Generator) -> dict:
    f32 = np.float32
    return {"instruction": ["walk forward while you feel contact on your back"] * B,
            "images": torch.from_numpy(rng.integers(0, 255, (B, 2, 3, 64, 64), dtype=np.uint8)),
            "state": torch.from_numpy(rng.uniform(-1, 1, (B, 46)).astype(f32)),
            "tactile": torch.from_numpy(rng.uniform(0, 2, (B, 4, 144)).astype(f32)),
            "action": torch.from_numpy(rng.uniform(-1, 1, (B, 40, 64)).astype(f32)),
            "tactile_future": torch.from_numpy(rng.uniform(0, 2, (B, 4, 144)).astype(f32)),
            "state_future": torch.from_numpy(rng.uniform(-1, 1, (B, 4, 46)).astype(f32)),
            "visual_future_latent": torch.from_numpy(rng.normal(size=(B, 4, 64)).astype(f32))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", type=Path, default=None,
                    help="a full-size checkpoint to load (default: write a random one)")
    ap.add_argument("--skip-full", action="store_true", help="only the tiny-width part")
    ap.add_argument("--calls", type=int, default=20)
    ap.add_argument("--steps", type=int, default=10)
    args = ap.parse_args()
    if not args.skip_full:
        from load_memory import load_memory, write_random

        load_memory("pi05", args.checkpoint or write_random("pi05"))
    from univlat.model.pi05.checkpoint import load_pi05
    from univlat.model.pi05.tiny import make_tiny_pi05

    torch.set_num_threads(2)
    tiny = make_tiny_pi05(Path(tempfile.mkdtemp()) / "tiny")
    policies = {v: load_pi05(tiny, v, state_dim=46, action_dim=64, horizon=40)[0]
                for v in ("no_tactile", "univlat")}
    rng = np.random.default_rng(0)
    med = measure(policies, _batch(1, rng), _batch(8, rng), args.calls, args.steps)
    print(table("pi0.5 with touch at tiny width (2 views 64x64 -> 56x56, 2 CPU threads)",
                med, 8))


if __name__ == "__main__":
    main()
