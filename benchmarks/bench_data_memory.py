"""Peak memory of a training run's data path as the dataset grows: it must stay flat.

    python benchmarks/bench_data_memory.py [--episodes 4 16 64] [--size 480x640] [--frames 50]

Generates datasets of N episodes of stereo video at 50 Hz (H.264, plus the G1's state, motion
tokens and the JQ garment's raw skin), written by our streaming writer. Then, in a fresh process
per dataset and path, reads it as training does (`lerobot_training_inputs`: skin preprocessing,
frozen-encoder features cached on disk, the toy encoder so that the encoder's own weights do
not dominate) and draws 20 shuffled batches of 32 windows, and reports that process's peak
RSS. Paths: `deferred` (each episode's video decoded only to encode it, the features read back
by memory map from the on-disk cache) and `eager` (the old path: every episode's frames read
first, the features held in memory; only up to --eager-max episodes, it needs the whole video
in memory). The writer's own peak RSS is
reported too.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


def write_dataset(root: Path, episodes: int, frames: int, size: tuple[int, int]) -> None:
    from univlat.data.lerobot_writer import LeRobotWriter
    from univlat.tactile.layout import jq_garment

    H, W = size
    layout = jq_garment()
    features = {"observation.state": {"dtype": "float32", "shape": [46], "names": None},
                "action": {"dtype": "float32", "shape": [64], "names": None},
                **{f"observation.tactile.{d.name}": {"dtype": "uint8", "shape": [d.channels],
                                                     "names": None} for d in layout.devices},
                **{f"observation.images.ego_view_{s}": {
                    "dtype": "video", "shape": [H, W, 3], "names": ["height", "width", "channel"]}
                   for s in ("left", "right")}}
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:H, 0:W]
    w = LeRobotWriter(root, 50, features, codec="libx264",
                      modality={"action": {"motion_token": {"start": 0, "end": 64}}})
    for _ in range(episodes):
        phase = rng.uniform(0, 2 * np.pi)
        video = np.stack([((np.sin(xx / 40 + yy / 60 + phase + t / 8) + 1) * 120)
                          .astype(np.uint8) for t in range(frames)])[..., None].repeat(3, -1)
        ep = {"observation.state": rng.normal(size=(frames, 46)).astype(np.float32),
              "action": rng.uniform(-0.9, 0.9, (frames, 64)).astype(np.float32),
              **{f"observation.tactile.{d.name}": rng.integers(0, 40, (frames, d.channels))
                 .astype(np.uint8) for d in layout.devices},
              "observation.images.ego_view_left": video,
              "observation.images.ego_view_right": video[:, :, ::-1]}
        w.add_episode(ep, "walk and tap")
    w.finalize()


def child(root: str, cache: str, defer: bool) -> None:
    """One training data path in this process; prints its peak RSS as JSON."""
    import torch
    from torch.utils.data import DataLoader

    from univlat.config import make_config
    from univlat.data.windows import WindowDataset, collate_windows
    from univlat.model.backbone import build_backbone
    from univlat.tactile.layout import jq_garment
    from univlat.train.inputs import layout_overrides, lerobot_training_inputs

    torch.set_num_threads(2)
    layout = jq_garment()
    cfg = make_config("tiny", "univlat", **{"backbone.kind": "toy"}, **layout_overrides(layout))
    encoder = build_backbone(cfg.backbone, cfg.head.backbone_embedding_dim)
    t = time.perf_counter()
    # eager = the old path whole: every frame read first, the features held in memory
    episodes, norm = lerobot_training_inputs([root], cfg, layout, encoder,
                                             cache_dir=Path(cache) if defer else False,
                                             progress=False, defer_frames=defer)
    load_s = time.perf_counter() - t
    ds = WindowDataset(episodes, normalizer=norm)
    loader = DataLoader(ds, batch_size=32, shuffle=True, collate_fn=collate_windows,
                        generator=torch.Generator().manual_seed(0))
    t, drawn = time.perf_counter(), 0
    while drawn < 20:  # another epoch when a small dataset runs out
        for _ in zip(range(20 - drawn), loader, strict=False):
            drawn += 1
    wps = 20 * 32 / (time.perf_counter() - t)
    print(json.dumps({"rss_mib": peak_rss_mib(), "load_s": load_s, "windows_per_s": wps}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--episodes", type=int, nargs="+", default=[4, 16, 64])
    ap.add_argument("--frames", type=int, default=50, help="frames per episode (50 Hz)")
    ap.add_argument("--size", default="480x640", help="HxW of each of the two views")
    ap.add_argument("--eager-max", type=int, default=16)
    ap.add_argument("--child", nargs=3, metavar=("ROOT", "CACHE", "DEFER"), help=argparse.SUPPRESS)
    ap.add_argument("--write", nargs=2, metavar=("ROOT", "N"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    H, W = (int(v) for v in args.size.split("x"))
    if args.child:
        child(args.child[0], args.child[1], args.child[2] == "1")
        return
    if args.write:
        write_dataset(Path(args.write[0]), int(args.write[1]), args.frames, (H, W))
        print(json.dumps(peak_rss_mib()))
        return
    print(f"episodes of {args.frames} frames, 2 views {H}x{W} (H.264), the G1's state, tokens "
          "and 768 skin channels; peak RSS of a fresh process per row")
    print("| episodes | video (MiB decoded) | writer peak RSS | path | peak RSS (MiB) | "
          "load + encode (s) | windows/s |")
    print("|---:|---:|---:|---|---:|---:|---:|")
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.episodes:
            root = Path(tmp) / f"ds{n}"
            out = subprocess.run([sys.executable, __file__, "--write", str(root), str(n),
                                  "--frames", str(args.frames), "--size", args.size],
                                 capture_output=True, text=True, check=True)
            writer_rss = json.loads(out.stdout.strip().splitlines()[-1])
            decoded = n * args.frames * 2 * H * W * 3 / 2**20
            for defer in (True, False):
                if not defer and n > args.eager_max:
                    continue
                cache = Path(tmp) / f"cache{n}{int(defer)}"
                res = subprocess.run([sys.executable, __file__, "--child", str(root), str(cache),
                                      "1" if defer else "0"], capture_output=True, text=True)
                if res.returncode:
                    print(res.stderr[-2000:])
                    continue
                r = json.loads(res.stdout.strip().splitlines()[-1])
                print(f"| {n} | {decoded:.0f} | {writer_rss:.0f} | "
                      f"{'deferred' if defer else 'eager'} | {r['rss_mib']:.0f} | "
                      f"{r['load_s']:.1f} | {r['windows_per_s']:.0f} |", flush=True)


if __name__ == "__main__":
    main()
