"""Load memory at full size, measured the same way for every released kind: a fresh process
per load (its imports counted apart), RSS before, peak after the load, and peak after reading
every weight once (memory-mapped pages become resident as they are first read); that growth
against the file's bytes and against the loaded weights' own bytes (parameters and buffers in
the dtypes they were loaded in: 1.0 means no second copy at any point)."""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

_LOAD = r"""
import json, sys, time, torch
kind, path, mode = sys.argv[1:4]
serving = mode == "serving"
def rss(field):  # this address space's resident set (VmRSS) or its peak (VmHWM), in bytes
    for line in open("/proc/self/status"):
        if line.startswith(field + ":"):
            return int(line.split()[1]) * 1024
if kind == "gr00t":
    from univlat.model.gr00t.checkpoint import load_gr00t as load
    kw = {"head_dtype": None if serving else "auto"}
else:
    from univlat.model.pi05.checkpoint import load_pi05 as load
    kw = {"expert_dtype": None if serving else "auto", "state_dim": 46, "action_dim": 64,
          "horizon": 40}
before = rss("VmRSS")
t0 = time.perf_counter()
policy, report, _ = load(path, "univlat", inference_only=serving, backbone_dtype="bfloat16",
                         **kw)
dt = time.perf_counter() - t0
loaded = rss("VmHWM")
with torch.no_grad():
    for p in policy.parameters():
        p.sum()
params = sum(p.numel() for p in policy.parameters())
weights = sum(t.numel() * t.element_size() for t in (*policy.parameters(), *policy.buffers()))
print(json.dumps({"before": before, "loaded": loaded, "peak": rss("VmHWM"),
                  "file": report.file_bytes, "seconds": dt, "params": params,
                  "weights": weights}))
"""


def write_random(kind: str) -> Path:
    """A random full-size checkpoint in the release's layout, written by another process (its
    memory is not the measured one's)."""
    t0 = time.perf_counter()
    path = Path(tempfile.mkdtemp()) / f"{kind}-random"
    module = "univlat.model.gr00t.tiny" if kind == "gr00t" else "univlat.model.pi05.tiny"
    subprocess.run([sys.executable, "-c", f"import sys; from {module} import "
                    "write_random_release; write_random_release(sys.argv[1])", str(path)],
                   check=True)
    print(f"wrote a random full-size checkpoint in {time.perf_counter() - t0:.0f} s")
    return path


def load_memory(kind: str, path: Path) -> None:
    print(f"## load memory at full size ({path})")
    print("| load | parameters | file GiB | weights as loaded GiB | RSS before GiB | peak after "
          "load GiB | peak with every weight read GiB | (peak - before) / file | (peak - "
          "before) / weights | seconds |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for mode in ("serving", "training"):
        out = subprocess.run([sys.executable, "-c", _LOAD, kind, str(path), mode], check=True,
                             capture_output=True, text=True).stdout.strip().splitlines()[-1]
        r = json.loads(out)
        g = 2**30
        grown = r["peak"] - r["before"]
        print(f"| {mode} | {r['params'] / 1e9:.2f} B | {r['file'] / g:.2f} | "
              f"{r['weights'] / g:.2f} | {r['before'] / g:.2f} | {r['loaded'] / g:.2f} | "
              f"{r['peak'] / g:.2f} | {grown / r['file']:.2f} | {grown / r['weights']:.2f} | "
              f"{r['seconds']:.0f} |")
