"""Raw-frame training data (an encoder that reads pixels: the from-scratch baseline, GR00T's
Qwen3-VL) streamed from video against the old path that holds every frame.

    python benchmarks/bench_data_stream.py [--episodes 4 16 64] [--pixels 64 224]

Generates datasets of stereo H.264 at 50 Hz with the G1's state, tokens and skin (the writer of
bench_data_memory.py): for speed, 16 episodes of 250 frames at each encoder size (64, 224 px,
as the issue's reference figures); for memory, 4, 16 and 64 episodes of 100 frames at
640 x 480. Then, in a fresh process per row, reads it as training does
(`lerobot_training_inputs` with the from-scratch encoder, views in the deployment transform) and
draws 100 batches of 32 windows (each window: both views at t and their 4 future frames)
through a DataLoader:

- `held`: every episode's frames decoded first and held (the old path), shuffled windows;
- `streamed`: no frame held; data-loader workers decode 50-frame segments, batches planned by
  `SegmentBatchSampler` (16 resident segments per worker); state, actions and skin features
  memory-mapped from the column cache (written in `prepare`, into a fresh folder).

- `LeRobot`: LeRobot 0.6.1's `LeRobotDataset` with `delta_timestamps` for the same windows,
  when a LeRobot environment is there (`LEROBOT_PYTHON`, default
  ~/.cache/lerobot-ref-venv/bin/python; `../shared/tools/lerobot-reference-venv` builds it).

Peak RSS is the main process's plus its largest worker's (pages of mapped files it touched
included, which the kernel can drop). A last line trains the tiny from-scratch policy for 100
steps on streamed frames with 2 workers and reports the share of a step spent waiting for data
(`time/data_s` / `time/step_s`, as the trainer logs them).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench_data_memory import write_dataset

BATCHES, BATCH = 100, 32
LEROBOT_PYTHON = Path(os.environ.get("LEROBOT_PYTHON",
                                     Path.home() / ".cache/lerobot-ref-venv/bin/python"))
# The same windows through LeRobot's own reader (delta_timestamps: both views at t and 4
# futures, the state, the 40-token chunk, 4 frames of each skin device), batch 32, shuffled.
LEROBOT_READER = """
import json, sys, time
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
root, batches = sys.argv[1], int(sys.argv[2])
probe = LeRobotDataset("local/bench", root=root)
fps = probe.fps
cams = [k for k in probe.meta.features if k.startswith("observation.images.")]
skin = [k for k in probe.meta.features if k.startswith("observation.tactile.")]
delta = {**{k: [i / fps for i in range(5)] for k in cams},
         **{k: [-i / fps for i in range(3, -1, -1)] for k in skin},
         "observation.state": [i / fps for i in range(5)],
         "action": [i / fps for i in range(40)]}
ds = LeRobotDataset("local/bench", root=root, delta_timestamps=delta)
loader = torch.utils.data.DataLoader(ds, batch_size=32, shuffle=True, num_workers=0,
                                     generator=torch.Generator().manual_seed(0))
it = iter(loader); next(it)
t = time.perf_counter()
for _ in range(batches):
    next(it)
print(json.dumps({"windows_per_s": batches * 32 / (time.perf_counter() - t),
                  "backend": getattr(ds, "_video_backend", "default")}))
"""


def _rss_mib(who: int) -> float:
    return resource.getrusage(who).ru_maxrss / 1024  # Linux: KiB


def _inputs(root: str, pixels: int, defer: bool):
    from univlat.config import make_config
    from univlat.model.backbone import build_backbone
    from univlat.tactile.layout import jq_garment
    from univlat.train.inputs import layout_overrides, lerobot_training_inputs

    layout = jq_garment()
    cfg = make_config("tiny", "diffusion_policy", **{"backbone.image_size": pixels,
                                                     "optim.batch_size": BATCH,
                                                     "optim.steps": BATCHES},
                      **layout_overrides(layout))
    encoder = build_backbone(cfg.backbone, cfg.head.backbone_embedding_dim)
    # streamed: the state, actions and skin memory-mapped from a fresh column cache (written
    # here, inside `prepare`); held: in memory, the old path
    cache = Path(root).parent / f"cache-{os.getpid()}" if defer else False  # removed with root
    episodes, norm = lerobot_training_inputs([root], cfg, layout, encoder, cache_dir=cache,
                                             progress=False, defer_frames=defer)
    return cfg, episodes, norm


def child(root: str, mode: str, pixels: int, workers: int) -> None:
    """One row, in this process; prints JSON."""
    import torch
    from torch.utils.data import DataLoader

    from univlat.data.windows import WindowDataset, collate_windows
    from univlat.train.schedule import SegmentBatchSampler, StepBatchSampler

    torch.set_num_threads(1)
    t = time.perf_counter()
    cfg, episodes, norm = _inputs(root, pixels, defer=mode != "held")
    ds = WindowDataset(episodes, history=cfg.tactile.history, horizon=cfg.prediction.horizon,
                       chunk=cfg.head.action_horizon, normalizer=norm)
    prepare_s = time.perf_counter() - t
    if mode == "train":
        from univlat.train.trainer import RunSettings, train_policy

        with tempfile.TemporaryDirectory() as out:
            run = RunSettings(out_dir=Path(out), num_workers=workers, progress=False,
                              tensorboard=False, log_every=10, save_every=10**9)
            train_policy(cfg, ds, norm, run)
            rows = [json.loads(line) for line in (Path(out) / "metrics.jsonl").open()][1:]
        step = sum(r["time/step_s"] for r in rows) / len(rows)  # the first 10 steps warm up
        data = sum(r["time/data_s"] for r in rows) / len(rows)
        print(json.dumps({"step_s": step, "data_s": data, "rss_mib": _rss_mib(0)}))
        return
    if ds.plan is not None:
        sampler = SegmentBatchSampler(ds.plan, BATCH, workers=workers, resident=ds.resident)
    else:
        sampler = StepBatchSampler(len(ds), BATCH)
    loader = DataLoader(ds, batch_sampler=sampler, collate_fn=collate_windows,
                        num_workers=workers)
    batches = iter(loader)
    next(batches)  # workers started, first segments decoded
    t = time.perf_counter()
    for _ in range(BATCHES):
        next(batches)
    wps = BATCHES * BATCH / (time.perf_counter() - t)
    del batches, loader  # the workers exit: their peak shows in RUSAGE_CHILDREN
    print(json.dumps({"rss_mib": _rss_mib(resource.RUSAGE_SELF)
                      + (_rss_mib(resource.RUSAGE_CHILDREN) if workers else 0.0),
                      "prepare_s": prepare_s, "windows_per_s": wps}))


def _run_child(*argv: str) -> dict | None:
    res = subprocess.run([sys.executable, __file__, "--child", *argv], capture_output=True,
                         text=True)
    if res.returncode:
        print(res.stderr[-2000:])
        return None
    return json.loads(res.stdout.strip().splitlines()[-1])


def _lerobot_reader(root: Path, batches: int) -> dict | None:
    """LeRobot's reader on the same dataset, when a LeRobot environment is there."""
    if not LEROBOT_PYTHON.is_file() or batches < 1:
        return None
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    res = subprocess.run([str(LEROBOT_PYTHON), "-c", LEROBOT_READER, str(root), str(batches)],
                         capture_output=True, text=True,
                         env={**env, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1"})
    if res.returncode:
        print(res.stderr[-2000:])
        return None
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--episodes", type=int, nargs="+", default=[4, 16, 64],
                    help="dataset sizes for the memory rows (640 x 480 stereo)")
    ap.add_argument("--frames", type=int, default=100, help="frames per episode (50 Hz)")
    ap.add_argument("--pixels", type=int, nargs="+", default=[64, 224],
                    help="video and encoder sizes for the speed rows")
    ap.add_argument("--speed-episodes", type=int, default=16)
    ap.add_argument("--speed-frames", type=int, default=250)
    ap.add_argument("--lerobot-batches", type=int, default=5,
                    help="batches through LeRobot's reader (LEROBOT_PYTHON), 0 for none")
    ap.add_argument("--held-max", type=int, default=16, help="largest dataset held in memory")
    ap.add_argument("--child", nargs=4, metavar=("ROOT", "MODE", "PIXELS", "WORKERS"),
                    help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.child[0], args.child[1], int(args.child[2]), int(args.child[3]))
        return
    header = ("| episodes | video | encoder px | path | workers | peak RSS (MiB) | prepare (s) "
              "| windows/s |\n|---:|---|---:|---|---:|---:|---:|---:|")
    print(f"{BATCHES} batches of {BATCH} windows (each: both views at t and their 4 future "
          "frames) after a first batch that starts the workers; a fresh process per row\n")

    def rows(root: Path, n: int, video: str, pixels: int, held: bool) -> None:
        for mode, workers in ([("held", 0)] if held else []) + [("streamed", 0),
                                                                ("streamed", 2)]:
            r = _run_child(str(root), mode, str(pixels), str(workers))
            if r is not None:
                print(f"| {n} | {video} | {pixels} | {mode} | {workers} | {r['rss_mib']:.0f} | "
                      f"{r['prepare_s']:.1f} | {r['windows_per_s']:.0f} |", flush=True)

    with tempfile.TemporaryDirectory() as tmp:
        print(f"speed: {args.speed_episodes} episodes of {args.speed_frames} frames, stereo "
              "H.264 at the encoder's size\n" + header)
        for pixels in args.pixels:
            root = Path(tmp) / f"speed{pixels}"
            write_dataset(root, args.speed_episodes, args.speed_frames, (pixels, pixels))
            rows(root, args.speed_episodes, f"{pixels}x{pixels}", pixels, held=True)
            lerobot = _lerobot_reader(root, args.lerobot_batches)
            if lerobot is not None:
                print(f"| {args.speed_episodes} | {pixels}x{pixels} | - | LeRobot 0.6.1 "
                      f"LeRobotDataset ({lerobot['backend']}) | 0 | - | - | "
                      f"{lerobot['windows_per_s']:.0f} |", flush=True)
            if pixels == args.pixels[0]:
                r = _run_child(str(root), "train", str(pixels), "2")
        print(f"\nmemory: episodes of {args.frames} frames, stereo 480x640 H.264, encoder at "
              f"{args.pixels[-1]} px\n" + header)
        for n in args.episodes:
            root = Path(tmp) / f"ds{n}"
            write_dataset(root, n, args.frames, (480, 640))
            rows(root, n, "480x640", args.pixels[-1], held=n <= args.held_max)
        if r is not None:
            print(f"\ntraining the tiny from-scratch policy at {args.pixels[0]} px on streamed "
                  f"frames, 2 workers: {r['step_s'] * 1e3:.0f} ms a step, "
                  f"{r['data_s'] * 1e3:.1f} ms of it waiting for data "
                  f"({100 * r['data_s'] / r['step_s']:.1f} %)")


if __name__ == "__main__":
    main()
