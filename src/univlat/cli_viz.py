"""`univlat viz`: a recorded episode's cameras, state, actions, events and whole-body touch in
rerun; and the `--viz` options other commands share."""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any


def add_viz_options(p: argparse.ArgumentParser, live: bool = True) -> None:
    """--viz (live commands), --viz-save, --viz-connect: where the rerun log goes."""
    if live:
        p.add_argument("--viz", action="store_true", help="log the run to rerun live (a "
                       "viewer is spawned unless --viz-save or --viz-connect says otherwise); "
                       "needs the viz extra")
    save = ("--viz-save",) if live else ("--save", "--viz-save")
    connect = ("--viz-connect",) if live else ("--connect", "--viz-connect")
    p.add_argument(*save, dest="viz_save", default=None, metavar="FILE.rrd",
                   help="write the rerun log to this file instead of a viewer" +
                   (" (several episodes: FILE_<seed>.rrd each)" if live else ""))
    p.add_argument(*connect, dest="viz_connect", default=None, metavar="URL",
                   help="send the rerun log to a running viewer, e.g. "
                   "rerun+http://127.0.0.1:9876/proxy")


def viz_sink(args: argparse.Namespace) -> dict[str, Any]:
    """The TouchLog.open sink arguments the options chose (spawn a viewer by default)."""
    if args.viz_save:
        return {"save": args.viz_save}
    if args.viz_connect:
        return {"connect": args.viz_connect}
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY")
                                                 or os.environ.get("WAYLAND_DISPLAY")):
        raise ValueError("no display to open a rerun viewer on (DISPLAY is unset): write a "
                         "file with --save FILE.rrd (or --viz-save) and open it where there is "
                         "one, or send to a running viewer with --connect URL")
    return {"spawn": True}


def live_viz_sink(args: argparse.Namespace) -> dict[str, Any] | None:
    """--viz / --viz-save / --viz-connect of a live command: the sink, or None when none was
    asked; a missing rerun fails here, before the run starts."""
    from univlat.viz import require_rerun

    if not (args.viz or args.viz_save or args.viz_connect):
        return None
    require_rerun()
    return viz_sink(args)


def cmd_viz(args: argparse.Namespace) -> int:
    from univlat.tactile.layout import load_layout
    from univlat.viz.dataset_view import log_dataset_episode

    summary = log_dataset_episode(args.dataset, args.episode, load_layout(args.layout),
                                  deadband=args.deadband, baseline_frames=args.baseline_frames,
                                  progress=not args.quiet, frames=args.frames,
                                  **viz_sink(args))
    where = args.viz_save or args.viz_connect or "the rerun viewer"
    print(f"logged {summary['frames']} frames ({len(summary['cameras'])} cameras, skin "
          f"{summary['skin'] or 'none'}, {summary['events']} events) to {where}")
    return 0


def _frame_span(text: str) -> tuple[int, int | None]:
    start, sep, stop = text.partition(":")
    try:
        if not sep:
            raise ValueError
        return int(start or 0), (int(stop) if stop else None)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected START:STOP frame indices, got {text!r}"
                                         ) from None


def add_viz_command(sub: argparse._SubParsersAction) -> None:
    from univlat.cli_args import HelpFormatter, bounded_int, finite_float

    v = sub.add_parser("viz", help="show a recorded episode in rerun: cameras, state, actions, "
                       "task events and the skin as a body map", formatter_class=HelpFormatter)
    v.add_argument("dataset", help="a LeRobot dataset directory")
    v.add_argument("--episode", type=bounded_int(0), default=0,
                   help="episode position in the dataset")
    add_viz_options(v, live=False)
    v.add_argument("--frames", type=_frame_span, default=None, metavar="START:STOP",
                   help="log only these frames of the episode (STOP may be left out)")
    v.add_argument("--layout", default=None, help="skin layout JSON (default: the JQ garment)")
    v.add_argument("--deadband", type=finite_float(0.0), default=2.0,
                   help="counts below this after the baseline are noise (shown as 0)")
    v.add_argument("--baseline-frames", type=bounded_int(1), default=10,
                   help="the skin baseline: the mean of the episode's first frames")
    v.add_argument("--quiet", action="store_true", help="no progress bar")
    v.set_defaults(func=cmd_viz)
