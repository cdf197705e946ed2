"""The `univlat` command."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np

from univlat.config import PRESETS, VARIANTS, ConfigError


def _parse_overrides(items: list[str]) -> dict:
    out = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected KEY=VALUE, e.g. head.num_layers=2")
        key, raw = item.split("=", 1)
        try:
            out[key] = json.loads(raw)
        except json.JSONDecodeError:
            out[key] = raw  # a bare string
    return out


def cmd_train(args: argparse.Namespace) -> int:
    from univlat.config import backbone_kind_for, make_config
    from univlat.data.normalize import Normalizer
    from univlat.data.synthetic import make_backtap_episodes
    from univlat.model.backbone import build_backbone
    from univlat.model.visual_cache import cache_visual_features
    from univlat.train.inputs import training_windows

    if args.data != ["synthetic"]:
        from univlat.data.hub import resolve_dataset

        args.data = [resolve_dataset(d) for d in args.data]  # hub repo ids -> cached snapshots
    overrides = {"backbone.kind": backbone_kind_for(args.variant, args.backbone),
                 **_parse_overrides(args.set)}
    for key, value in (("optim.steps", args.steps), ("optim.batch_size", args.batch_size),
                       ("optim.lr", args.lr), ("optim.grad_accum", args.grad_accum),
                       ("optim.seed", args.seed)):
        if value is not None:
            overrides[key] = value
    model = None
    if args.base is not None:
        return _train_on_base(args, overrides)
    if args.data == ["synthetic"]:
        cfg = make_config(args.preset, args.variant, **overrides)
        episodes = make_backtap_episodes(args.episodes, seed=cfg.optim.seed, frames=args.frames)
        encoder = build_backbone(cfg.backbone, cfg.head.backbone_embedding_dim)
        cache_visual_features(episodes, encoder, progress=not args.quiet)
        normalizer = Normalizer.fit(episodes)
    else:
        from univlat.data.lerobot import DatasetError, LeRobotDataset
        from univlat.data.lerobot_source import DatasetKeys, check_dataset
        from univlat.data.report import recorded_task
        from univlat.tactile.layout import load_layout
        from univlat.train.inputs import layout_overrides, lerobot_training_inputs

        layout = load_layout(args.layout)
        chunk = {}
        if "head.action_horizon" not in overrides and any(map(recorded_task, args.data)):
            from univlat.sim.tasks import recorded_chunk_overrides  # the sim extra's tasks

            chunk = recorded_chunk_overrides(args.data)
        if chunk:
            logging.getLogger("univlat").info(
                "the recording's task predicts %d-token chunks (head.action_horizon; --set "
                "head.action_horizon=N to change)", chunk["head.action_horizon"])
            overrides.update(chunk)
        cfg = make_config(args.preset, args.variant, **overrides, **layout_overrides(layout))
        for path in args.data:  # the cheap checks before the backbone loads (seconds to minutes)
            problems = check_dataset(LeRobotDataset(path), layout, DatasetKeys(), cfg.state_dim,
                                     cfg.action_dim)
            if problems:
                raise DatasetError("; ".join(problems))
        encoder = build_backbone(cfg.backbone, cfg.head.backbone_embedding_dim)
        cache = False if args.no_visual_cache else (Path(args.cache_dir) if args.cache_dir
                                                    else True)
        episodes, normalizer = lerobot_training_inputs(
            args.data, cfg, layout, encoder, deadband=args.deadband, cache_dir=cache,
            progress=not args.quiet)
    dataset = training_windows(cfg, episodes, normalizer, args.segment_frames,
                               args.resident_segments)
    return _run_training(args, cfg, dataset, normalizer, model)


def _run_training(args: argparse.Namespace, cfg, dataset, normalizer, model) -> int:
    from univlat.train.trainer import RunSettings, train_policy

    run = RunSettings(out_dir=Path(args.out), log_every=args.log_every,
                      save_every=args.save_every, num_workers=args.workers,
                      precision=args.precision, resume=args.resume, progress=not args.quiet,
                      tensorboard=not args.no_tensorboard,
                      init_head=Path(args.init_head) if args.init_head else None,
                      on_nonfinite=args.on_nonfinite, log_windows=args.log_windows)
    _, last = train_policy(cfg, dataset, normalizer, run, model=model)
    losses = {k: round(v, 4) for k, v in last.items() if k.startswith("loss")}
    logging.getLogger("univlat").info("final losses: %s (all metrics: %s)", json.dumps(losses),
                                      Path(args.out) / "metrics.jsonl")
    return 0


def _train_on_base(args: argparse.Namespace, overrides: dict) -> int:
    """`train --base PATH`: the variant's policy on a GR00T N1.7 or pi0.5 checkpoint (the VLM
    frozen; the action head or expert, its encoders and decoders, the tactile pathway and the
    predictors trained), on LeRobot datasets with skin, with the G1's interface (46-dim state,
    40 x 64 motion tokens)."""
    from univlat.tactile.layout import load_layout
    from univlat.train.base import prepare_base_run

    if args.data == ["synthetic"]:
        raise ConfigError("--base: train on LeRobot datasets (--data DIR ...); the synthetic "
                          "task has no camera views for the VLM")
    if args.init_head:
        raise ConfigError("--base loads the whole checkpoint; --init-head is for the stand-in "
                          "backbone")
    cache = False if args.no_visual_cache else (Path(args.cache_dir) if args.cache_dir else True)
    run = prepare_base_run(args.base, args.variant, args.data, load_layout(args.layout),
                           overrides=overrides, embodiment=args.embodiment,
                           deadband=args.deadband, cache_dir=cache, progress=not args.quiet,
                           segment_frames=args.segment_frames,
                           resident_segments=args.resident_segments)
    return _run_training(args, run.model.cfg, run.dataset, run.normalizer, run.model)


def cmd_demo(args: argparse.Namespace) -> int:
    from univlat.demo import DemoSettings, format_table, run_demo, summarise

    s = DemoSettings(out_dir=Path(args.out), variants=tuple(args.variants), preset=args.preset,
                     backbone=args.backbone, train_episodes=args.episodes,
                     eval_episodes=args.eval_episodes, steps=args.steps,
                     batch_size=args.batch_size, lr=args.lr, progress=not args.quiet)
    rows = run_demo(s)
    print(format_table(rows))
    print(summarise(rows))
    print(f"results: {s.out_dir / 'results.md'}")
    return 0


def cmd_data(args: argparse.Namespace) -> int:
    from univlat.data import report
    from univlat.data.hub import resolve_dataset
    from univlat.tactile.layout import load_layout

    if getattr(args, "paths", None) and args.data_command in ("info", "validate"):
        args.paths = [resolve_dataset(p) for p in args.paths]
    if args.data_command == "stats":
        args.path = resolve_dataset(args.path)

    if args.data_command == "info":
        from univlat.eval.tables import TASK_TITLES

        print(report.dataset_table(args.paths, TASK_TITLES))
        return 0
    if args.data_command == "stats":
        from univlat.data.lerobot import LeRobotDataset

        ds = LeRobotDataset(args.path)
        if args.recompute:
            from univlat.data.lerobot_stats import recompute_stats, write_stats

            write_stats(ds.root, recompute_stats(ds, progress=not args.quiet))
            ds = LeRobotDataset(args.path)
        print("| feature | dims | min | max | mean | std | q01 | q99 |")
        print("|---|---:|---:|---:|---:|---:|---:|---:|")
        for key, st in sorted(ds.stats().items()):
            vals = {k: float(np.mean(st[k])) for k in ("min", "max", "mean", "std", "q01", "q99")
                    if k in st}
            dims = int(np.size(st.get("mean", [])))
            print(f"| {key} | {dims} | " + " | ".join(f"{vals.get(k, float('nan')):.3g}" for k in
                                                    ("min", "max", "mean", "std", "q01", "q99"))
                  + " |")
        return 0
    if args.data_command == "validate":
        layout = load_layout(args.layout)
        warnings: list[str] = []
        problems = [p for path in args.paths
                    for p in report.validate_dataset(path, layout, deadband=args.deadband,
                                                     warnings=warnings)]
        for p in problems:
            print(f"problem: {p}")
        for w in warnings:
            print(f"warning: {w}")
        print(f"{len(problems)} problem(s), {len(warnings)} warning(s) in {len(args.paths)} "
              "dataset(s)")
        return 1 if problems else 0
    if args.data_command == "convert":
        from univlat.data.convert import convert_dataset

        out = convert_dataset(args.src, args.dst, codec=args.codec)
        print(f"wrote LeRobot v3.0 dataset {out} (one `action` column, meta/modality.json)")
        return 0
    if args.data_command == "add-skin":
        from univlat.data.skin_import import add_skin

        rows = add_skin(args.dataset, args.stream, args.out, rate_hz=args.rate,
                        max_age=args.max_age,
                        layout=load_layout(args.layout) if args.layout else None)
        print("| episode | device | samples | dropped | stale frames | frames before the "
              "first sample |")
        print("|---:|---|---:|---:|---:|---:|")
        for r in rows:
            print(f"| {r.episode} | {r.device} | {r.samples} | {r.dropped} | {r.stale} | "
                  f"{r.missing} |")
        print(f"wrote {args.out}: {len({r.device for r in rows})} skin devices on "
              f"{len({r.episode for r in rows})} episodes; {sum(r.dropped for r in rows)} "
              f"samples dropped, {sum(r.stale for r in rows)} stale frames in all")
        return 0
    if args.data_command == "synthetic":
        from univlat.data.synthetic import make_backtap_episodes

        episodes = make_backtap_episodes(args.episodes, seed=args.seed, frames=args.frames)
        out = report.episodes_to_lerobot(episodes, args.out, load_layout(None), codec=args.codec)
        print(f"wrote {len(episodes)} back-tap episodes to {out}")
        return 0
    raise ConfigError(f"unknown data command {args.data_command!r}")


def cmd_export(args: argparse.Namespace) -> int:
    from univlat.train.checkpoint import export_policy, latest_checkpoint

    src = Path(args.checkpoint)
    from univlat.model.checkpoint_io import has_weights

    if not has_weights(src):
        found = latest_checkpoint(src)
        if found is None:
            raise ConfigError(f"{src}: neither a checkpoint nor a run directory with one")
        src = found
    out = export_policy(src, args.out)
    print(f"exported {src} -> {out} (inference only: no predictors, no EMA teachers)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from univlat.cli_args import HelpFormatter, bounded_int, finite_float

    p = argparse.ArgumentParser(prog="univlat", description=(
        "Uni-VLaT: whole-body tactile adaptation of pretrained VLA policies."))
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", required=True)

    d = sub.add_parser("demo", help="train variants on the synthetic back-tap task and compare",
                       formatter_class=HelpFormatter)
    d.add_argument("--out", default="runs/demo", help="output directory")
    d.add_argument("--variants", nargs="+", default=["no_tactile", "tactile_no_pred",
                                                     "tactile_pred", "univlat"],
                   choices=VARIANTS, metavar="VARIANT", help=f"any of {', '.join(VARIANTS)}")
    d.add_argument("--preset", default="tiny", choices=PRESETS, help="model widths")
    d.add_argument("--backbone", default="embedded", choices=["embedded", "toy"],
                   help="embedded = pretrained MiniLM + EfficientNet-Lite0 shipped in packages")
    d.add_argument("--episodes", type=bounded_int(1), default=24,
                   help="training episodes (5 s each)")
    d.add_argument("--eval-episodes", type=bounded_int(1), default=6, help="held-out episodes")
    d.add_argument("--steps", type=bounded_int(1), default=1200,
                   help="optimiser steps per variant")
    d.add_argument("--batch-size", type=bounded_int(1), default=16, help="batch size")
    d.add_argument("--lr", type=finite_float(0.0, strict=True), default=3e-4,
                   help="peak lr (the paper's is 1e-4 for 50k steps; the short demo uses a "
                   "higher one)")
    d.add_argument("--quiet", action="store_true", help="no progress bars")
    d.set_defaults(func=cmd_demo)

    t = sub.add_parser("train", help="train one variant (the paper's recipe by default)",
                       formatter_class=HelpFormatter)
    t.add_argument("--preset", default="tiny", choices=PRESETS,
                   help="model widths (gr00t, pi05: the paper's)")
    t.add_argument("--variant", default="univlat", choices=VARIANTS, help="the paper's variant "
                   "or ablation to train")
    t.add_argument("--backbone", default="embedded", choices=["embedded", "toy"],
                   help="embedded = pretrained MiniLM + EfficientNet-Lite0 shipped in packages; "
                   "toy = tiny random encoders for tests")
    t.add_argument("--data", nargs="+", default=["synthetic"], metavar="PATH",
                   help="LeRobot datasets, one per task: directories or hub repo ids "
                   "(user/name[@revision], from the local Hugging Face cache, downloaded when "
                   "a network is there), or 'synthetic'; a simulator recording whose task "
                   "predicts its own chunk (Hugging: 8 tokens) trains at that length")
    t.add_argument("--layout", default=None,
                   help="skin layout file (JSON/YAML); default: the JQ garment")
    t.add_argument("--deadband", type=float, default=2.0,
                   help="counts below this, after baseline removal, are set to 0")
    t.add_argument("--cache-dir", default=None,
                   help="on-disk caches: frozen-encoder features, and the episodes' state, "
                        "actions and skin features memory-mapped in columns/ (default: "
                        "$UNIVLAT_CACHE or ~/.cache/univlat)")
    t.add_argument("--no-visual-cache", action="store_true",
                   help="no on-disk caches: encode frames again and hold the episodes' "
                        "columns in memory")
    t.add_argument("--segment-frames", type=bounded_int(1), default=None,
                   help="streamed video (an encoder trained on pixels): frames per segment "
                        "decoded at once (default 50)")
    t.add_argument("--resident-segments", type=bounded_int(1), default=None,
                   help="streamed video: decoded segments each data-loader worker holds, "
                        "default 16 (its memory: segments x (frames + horizon) x views x H x W "
                        "x 3 bytes; 640x480 stereo: 16 x 54 x 2 x 0.9 MB = 1.6 GB)")
    t.add_argument("--episodes", type=bounded_int(1), default=24, help="synthetic episodes")
    t.add_argument("--frames", type=bounded_int(8), default=250,
                   help="frames per synthetic episode")
    t.add_argument("--out", default="runs/train", help="run directory (checkpoints, metrics)")
    t.add_argument("--steps", type=bounded_int(1),
                   help="optimiser steps (default: the recipe's 50000)")
    t.add_argument("--batch-size", type=bounded_int(1),
                   help="global batch size (default: the recipe's 64)")
    t.add_argument("--lr", type=finite_float(0.0, strict=True),
                   help="peak learning rate (default: the preset's)")
    t.add_argument("--grad-accum", type=bounded_int(1),
                   help="gradient accumulation steps (default: 1)")
    t.add_argument("--seed", type=int, help="seed (default: the recipe's 42)")
    t.add_argument("--precision", default="auto", choices=["auto", "bf16", "fp32"],
                   help="auto: bf16 where the GPU has it, else fp32")
    t.add_argument("--workers", type=bounded_int(0), default=0,
                   help="data loader worker processes (an encoder that reads pixels, the "
                   "from-scratch baseline's or Qwen3-VL's, has its video decoded in them, 50-frame "
                   "segments at a time; 0: in the training process)")
    t.add_argument("--log-windows", action="store_true",
                   help="each process appends the windows it reads per step to "
                   "OUT/windows_rank<r>.jsonl (to check sharding and resumed order)")
    t.add_argument("--log-every", type=bounded_int(1), default=10,
                   help="steps between logged metrics")
    t.add_argument("--save-every", type=bounded_int(1), default=1000,
                   help="steps between checkpoints")
    t.add_argument("--on-nonfinite", default="stop", choices=["stop", "skip"],
                   help="a NaN or Inf loss or gradient: stop with an error naming the sample, "
                   "or skip that optimiser step (counted in metrics)")
    t.add_argument("--resume", action="store_true", help="continue from the latest checkpoint")
    t.add_argument("--base", metavar="PATH", default=None,
                   help="a released or fine-tuned GR00T N1.7 or pi0.5 checkpoint directory "
                   "(LeRobot's or openpi's layout): the policy is built on it whole (its VLM "
                   "frozen) and saved in its layout")
    t.add_argument("--embodiment", default="unitree_g1_sonic",
                   help="GR00T: the embodiment tag of --base whose projector row and "
                   "statistics are used")
    t.add_argument("--init-head", metavar="CKPT", default=None,
                   help="start the action head from a released GR00T checkpoint (safetensors "
                        "file or directory); build the policy with its widths (--preset gr00t)")
    t.add_argument("--no-tensorboard", action="store_true",
                   help="metrics to metrics.jsonl only")
    t.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override any config field, e.g. --set head.num_layers=2")
    t.add_argument("--quiet", action="store_true", help="no progress bars")
    t.set_defaults(func=cmd_train)

    dp = sub.add_parser("data", help="LeRobot datasets: info, stats, validate, convert, "
                        "add-skin, synthetic")
    dsub = dp.add_subparsers(dest="data_command", required=True)
    di = dsub.add_parser("info", help="episodes, frames and duration per task")
    di.add_argument("paths", nargs="+", metavar="PATH",
                    help="LeRobot dataset directories or hub repo ids (user/name[@revision])")
    dst = dsub.add_parser("stats", help="per-feature statistics from meta/stats.json")
    dst.add_argument("path", help="LeRobot dataset directory or hub repo id")
    dst.add_argument("--recompute", action="store_true",
                     help="rewrite meta/stats.json from the data first (every episode read, "
                     "videos decoded; combined per episode as LeRobot 0.6.1 does)")
    dst.add_argument("--quiet", action="store_true", help="no progress bar")
    dv = dsub.add_parser("validate", help="check datasets against the layout and the policy")
    dv.add_argument("paths", nargs="+", metavar="PATH",
                    help="LeRobot dataset directories or hub repo ids")
    dv.add_argument("--layout", default=None, help="skin layout file (default: the JQ garment)")
    dv.add_argument("--deadband", type=finite_float(0.0), default=2.0,
                    help="counts above the baseline that count as touch (as in train)")
    dc = dsub.add_parser("convert", help="write a v3.0 copy of a v2.1 or v3.0 dataset in "
                         "GR00T's schema: one `action` column (what LeRobot's policies read), "
                         "its parts named in meta/modality.json")
    dc.add_argument("src", help="dataset to read (v2.1 or v3.0)")
    dc.add_argument("dst", help="v3.0 dataset to write (must not exist)")
    dc.add_argument("--codec", default="libsvtav1", help="video codec (libsvtav1, libx264)")
    da = dsub.add_parser("add-skin", help="a copy of a dataset with a separately recorded "
                         "skin stream aligned onto its frames",
                         description="STREAM is a parquet file, one row per skin sample: "
                         "episode_index (int64), device (string), timestamp (float64 s on the "
                         "episode's clock, 0 at its first frame), counts (list of uint8 raw "
                         "counts). Each frame takes each device's latest sample at or before "
                         "it; videos are copied, not re-encoded.",
                         formatter_class=HelpFormatter)
    da.add_argument("dataset", help="LeRobot v3.0 dataset to extend")
    da.add_argument("stream", help="the skin recording (parquet, see above)")
    da.add_argument("--out", required=True, help="the new dataset (must not exist)")
    da.add_argument("--rate", type=finite_float(1e-3), default=100.0,
                    help="the skin's nominal sample rate (Hz), to count dropped samples")
    da.add_argument("--max-age", type=finite_float(0.0), default=0.025,
                    help="a frame whose latest sample is older than this (s) counts as stale")
    da.add_argument("--layout", default=None,
                    help="skin layout whose device channel counts the stream must match")
    dy = dsub.add_parser("synthetic", help="write the synthetic back-tap task as a LeRobot "
                         "dataset with raw skin counts",
                         formatter_class=HelpFormatter)
    dy.add_argument("out", help="dataset directory to write (must not exist)")
    dy.add_argument("--episodes", type=bounded_int(1), default=20, help="episodes")
    dy.add_argument("--frames", type=bounded_int(8), default=250, help="frames per episode")
    dy.add_argument("--seed", type=int, default=0, help="random seed")
    dy.add_argument("--codec", default="libsvtav1", help="video codec (libsvtav1, libx264)")
    dp.set_defaults(func=cmd_data)

    e = sub.add_parser("export", help="write a deployment copy of a checkpoint")
    e.add_argument("checkpoint", help="checkpoint directory or run directory")
    e.add_argument("out", help="output directory")
    e.set_defaults(func=cmd_export)
    return p


def _with_sim(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    from univlat.cli_checkpoint import add_checkpoint_commands
    from univlat.cli_eval import add_eval_commands
    from univlat.cli_serve import add_serve_commands, add_sim_robot_command
    from univlat.cli_sim import add_sim_commands
    from univlat.cli_viz import add_viz_command

    sub = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction))
    add_sim_robot_command(add_sim_commands(sub, VARIANTS))
    add_serve_commands(sub)
    add_eval_commands(sub, VARIANTS)
    add_checkpoint_commands(sub, VARIANTS)
    add_viz_command(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = _with_sim(build_parser()).parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
                        datefmt="%H:%M:%S")
    for noisy in ("transformers", "accelerate", "huggingface_hub", "OpenGL"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    try:
        return args.func(args)
    except (ConfigError, KeyError, ValueError, OSError, TimeoutError, ImportError) as err:
        print(f"univlat {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
