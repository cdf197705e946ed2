"""GR00T N1.7 on the CPU: load memory at full size, and the cost of touch at tiny width.

1. Load memory. A random checkpoint at the release's full size and layout (3.14 B parameters,
   bf16, sharded; `univlat.model.gr00t.tiny.write_random_release`) is loaded in a fresh process
   with univlat's strict loader, twice: for serving (the stored dtypes kept) and for training
   (fp32 master weights for the head, the frozen VLM kept in bf16). Printed: the checkpoint's
   bytes on disk, the process's RSS before loading (imports), its peak RSS (VmHWM), and what
   the load added over the file's bytes. The serving load assigns the file's (memory-mapped)
   tensors as the parameters, so its pages become resident as weights are first read; the
   peak is measured again after reading every weight once.
2. Touch at tiny width. The tiny checkpoint (`checkpoint make-tiny`) as no_tactile and as
   univlat, interleaved call by call: chunk latency (4 Euler steps, VL features and their
   keys/values computed once) and one training step (forward, backward, AdamW) at batch 8,
   medians and the ratio tactile / no tactile.

usage: python benchmarks/bench_gr00t.py [--checkpoint FULL_SIZE_DIR] [--skip-full]
                                        [--calls 20] [--steps 10]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import torch


def _batch(B: int, rng: np.random.Generator) -> dict:
    return {"instruction": ["walk forward while you feel contact on your back"] * B,
            "images": torch.from_numpy(rng.integers(0, 255, (B, 2, 3, 64, 64), dtype=np.uint8)),
            "state": torch.from_numpy(rng.normal(size=(B, 46)).astype(np.float32)),
            "tactile": torch.from_numpy(rng.uniform(0, 2, (B, 4, 144)).astype(np.float32)),
            "action": torch.from_numpy(rng.uniform(-1, 1, (B, 40, 64)).astype(np.float32)),
            "tactile_future": torch.from_numpy(rng.uniform(0, 2, (B, 4, 144)).astype(np.float32)),
            "state_future": torch.from_numpy(rng.normal(size=(B, 4, 46)).astype(np.float32)),
            "visual_future_latent": torch.from_numpy(rng.normal(size=(B, 4, 128))
                                                     .astype(np.float32))}


def touch_cost(calls: int, steps: int) -> None:
    from touch_cost import measure, table

    from univlat.model.gr00t.checkpoint import load_gr00t
    from univlat.model.gr00t.tiny import make_tiny_gr00t

    torch.set_num_threads(2)
    tiny = make_tiny_gr00t(Path(tempfile.mkdtemp()) / "tiny")
    policies = {v: load_gr00t(tiny, v)[0] for v in ("no_tactile", "univlat")}
    rng = np.random.default_rng(0)
    med = measure(policies, _batch(1, rng), _batch(8, rng), calls, steps)
    print(table("touch at tiny width (tiny GR00T N1.7 checkpoint, 2 views 64x64 -> 256x256, "
                "2 CPU threads)", med, 8))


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

        load_memory("gr00t", args.checkpoint or write_random("gr00t"))
    touch_cost(args.calls, args.steps)


if __name__ == "__main__":
    main()
