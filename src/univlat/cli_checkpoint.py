"""`univlat checkpoint inspect | make-tiny`: released checkpoints, what they are and how they
load, and a small random one in the same layout."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def cmd_inspect(args: argparse.Namespace) -> int:
    from univlat.config import ConfigError
    from univlat.model.checkpoint_io import release_kind

    kind = release_kind(args.path)
    if kind == "gr00t":
        from univlat.model.gr00t.inspect import format_report, inspect_checkpoint

        report = inspect_checkpoint(args.path, args.variant, args.embodiment)
    elif kind == "pi05":
        from univlat.model.pi05.inspect import format_report, inspect_checkpoint
        from univlat.train.base import G1_ACTION_DIM, G1_HORIZON, G1_STATE_DIM

        interface = {} if args.released_interface else {
            "state_dim": G1_STATE_DIM, "action_dim": G1_ACTION_DIM, "horizon": G1_HORIZON}
        report = inspect_checkpoint(args.path, args.variant, **interface)
    else:
        raise ConfigError(f"{args.path}: neither a GR00T N1.7 checkpoint (config.json with "
                          "model_type Gr00tN1d7) nor a pi0.5 one (LeRobot's PI05Config, or "
                          "openpi's converted config.json)")
    print(json.dumps(report, indent=2) if args.json else format_report(report))
    return 0 if report["load"]["ok"] else 1


def cmd_make_tiny(args: argparse.Namespace) -> int:
    import torch

    dtype = getattr(torch, args.dtype)
    if args.kind == "pi05":
        from univlat.model.pi05.tiny import make_tiny_pi05

        out = make_tiny_pi05(Path(args.out), args.layout, seed=args.seed, dtype=dtype)
        print(f"wrote a tiny random pi0.5 checkpoint ({args.layout} layout) to {out}")
        return 0
    from univlat.model.gr00t.tiny import make_tiny_gr00t

    out = make_tiny_gr00t(Path(args.out), seed=args.seed, shards=args.shards, dtype=dtype)
    print(f"wrote a tiny random GR00T N1.7 checkpoint (released layout) to {out}")
    return 0


def add_checkpoint_commands(sub: argparse._SubParsersAction, variants: tuple[str, ...]) -> None:
    from univlat.cli_args import HelpFormatter, bounded_int

    c = sub.add_parser("checkpoint", help="GR00T N1.7 and pi0.5 checkpoints: inspect, "
                       "make-tiny")
    csub = c.add_subparsers(dest="checkpoint_command", required=True)
    i = csub.add_parser("inspect", help="what a checkpoint is and what loading it into a "
                        "variant would do (non-zero exit when it would not load)",
                        formatter_class=HelpFormatter)
    i.add_argument("path", help="checkpoint directory")
    i.add_argument("--variant", default=None, choices=variants,
                   help="the variant to load it as (default: a fine-tune's own, else "
                   "no_tactile)")
    i.add_argument("--embodiment", default="unitree_g1_sonic",
                   help="GR00T: embodiment tag whose projector row and statistics are used")
    i.add_argument("--released-interface", action="store_true",
                   help="pi0.5: load with the release's action width and horizon, not the "
                   "G1's (46-dim state, 40 x 64 motion tokens, as train --base does)")
    i.add_argument("--json", action="store_true", help="print the report as JSON")
    i.set_defaults(func=cmd_inspect)
    t = csub.add_parser("make-tiny", help="write a small random checkpoint in exactly the "
                        "released layout (for tests, and for users without the weights)",
                        formatter_class=HelpFormatter)
    t.add_argument("out", help="directory to write (must not exist)")
    t.add_argument("--kind", default="gr00t-n1.7", choices=["gr00t-n1.7", "pi05"],
                   help="which released model")
    t.add_argument("--layout", default="lerobot", choices=["lerobot", "openpi"],
                   help="pi0.5: LeRobot's pi05_base layout or openpi's PyTorch conversion")
    t.add_argument("--seed", type=int, default=0, help="seed of the random weights")
    t.add_argument("--shards", type=bounded_int(1), default=2,
                   help="GR00T: safetensors shards")
    t.add_argument("--dtype", default="bfloat16", choices=["bfloat16", "float32"],
                   help="stored dtype (the release's is bfloat16)")
    t.set_defaults(func=cmd_make_tiny)
