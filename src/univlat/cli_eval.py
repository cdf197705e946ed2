"""`univlat experiment` and `univlat report`: the paper's tables and figures from one command."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from univlat.eval.experiment import ExperimentSettings


def experiment_settings(args: argparse.Namespace) -> ExperimentSettings:
    """The settings `univlat experiment` runs: the profile's, with what the flags override."""
    from univlat.eval.experiment import ExperimentSettings

    kw = {"out_dir": Path(args.out), "workers": args.workers, "progress": not args.quiet,
          "traces": not args.no_traces}
    for key in ("demos", "steps", "batch_size", "lr", "record_seed", "dart_noise", "deadband"):
        if getattr(args, key) is not None:
            kw[key] = getattr(args, key)
    if args.steps is not None:
        kw["task_steps"] = {}  # --steps is every task's length
    if args.dart_noise is not None:
        kw["task_dart"] = {}  # --dart-noise is every task's recording
    if args.base:
        kw["bases"] = tuple(Path(p) for p in args.base)
        kw["embodiment"] = args.embodiment
    matrix = {}
    if args.tasks:
        matrix["tasks"] = tuple(args.tasks)
    if args.seeds:
        matrix["seeds"] = tuple(args.seeds)
    if args.episodes is not None:
        matrix["episodes"] = args.episodes
    if args.profile == "quick":
        if args.variants:
            matrix["variants"] = tuple(args.variants)
        s = ExperimentSettings.quick(**matrix, **kw)
    else:
        if args.variants:
            raise SystemExit(f"univlat experiment: --variants applies to --profile quick; the "
                             f"{args.profile} profile runs its own matrix")
        make = ExperimentSettings.full if args.profile == "full" else ExperimentSettings.medium
        s = make(**matrix, **kw)
    return s


def cmd_experiment(args: argparse.Namespace) -> int:
    from univlat.eval.experiment import run_experiment
    from univlat.eval.report import write_report

    s = experiment_settings(args)
    results = run_experiment(s)
    print(f"timings (s): {json.dumps(s.timings)}")
    datasets = sorted(p for p in (s.out_dir / "data").glob("*") if p.is_dir())
    report = write_report([results.path], s.out_dir / "report", datasets=datasets)
    print(f"results: {results.path}\nreport: {report}")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from univlat.eval.report import write_report

    out = Path(args.out or Path(args.results[0]).parent / "report")
    report = write_report(args.results, out, datasets=args.datasets or [],
                          figures=not args.no_figures)
    print(report.read_text())
    print(f"written: {report}")
    return 0


def cmd_contact(args: argparse.Namespace) -> int:
    from univlat.eval.contact import (
        contact_device,
        figure_path,
        plot_contact_dynamics,
        source_task,
        trace_from_dataset,
        trace_from_rollout,
    )
    from univlat.eval.tables import TASK_TITLES

    tasks = {source_task(item.partition("@")[0]) for item in args.sources}
    task = tasks.pop() if len(tasks) == 1 else None  # the title names one task, or none
    device = args.device or contact_device(task)
    traces = []
    for item in args.sources:
        path, _, episode = item.partition("@")
        traces.append(trace_from_rollout(path, device=device) if path.endswith(".npz")
                      else trace_from_dataset(path, int(episode or 0), device=device))
    where = device.replace("_", " ")
    title = (f"{TASK_TITLES.get(task, task)} contact dynamics ({where})" if task
             else f"Contact dynamics ({where})")
    out = figure_path(args.out, f"contact_{task or 'traces'}")
    out = plot_contact_dynamics(traces, out, title=title, align_to=args.align_to)
    print(f"written: {out}")
    return 0


def add_eval_commands(sub: argparse._SubParsersAction, variants: tuple[str, ...]) -> None:
    from univlat.cli_args import (
        TASK_NAMES,
        HelpFormatter,
        add_scale_options,
        bounded_int,
        finite_float,
    )

    fmt = HelpFormatter
    e = sub.add_parser("experiment", help="tasks x variants x seeds: demonstrations, training, "
                       "closed-loop rollouts (resumable), then the report", formatter_class=fmt)
    e.add_argument("--profile", default="quick", choices=["quick", "medium", "full"],
                   help="quick: Back-Tap, 3 variants, 10 rollouts (CPU, ~16 min); medium: 5 "
                   "tasks x 4 variants x 10, a second seed on Back-Tap, Basket and Hugging, "
                   "the ablations on Back-Tap and Sweeping; Back-Tap 3600 steps, Basket and "
                   "Hugging 7200, Sweeping and Cleanup 14400 (about 9 h on 2 CPU cores, "
                   "resumable); "
                   "full: the paper's matrix (5 tasks x 4 variants x 20, ablations x 10, DP "
                   "baseline; for a GPU box)")
    e.add_argument("--out", default="runs/experiment", help="output directory (resumes)")
    e.add_argument("--tasks", nargs="+", choices=TASK_NAMES, default=None,
                   help="tasks (default: the profile's)")
    e.add_argument("--variants", nargs="+", choices=variants, default=None, metavar="VARIANT",
                   help="variants (quick profile only), any of: " + ", ".join(variants)
                   + " (default: the profile's)")
    e.add_argument("--seeds", nargs="+", type=int, default=None,
                   help="training seeds (default: the profile's, 42)")
    e.add_argument("--episodes", type=bounded_int(1), default=None,
                   help="rollouts per cell (default: quick 10, full 20)")
    add_scale_options(e)
    e.add_argument("--lr", type=finite_float(0.0, strict=True), default=None,
                   help="peak learning rate (default: 3e-4 on the stand-in, a --base's own recipe)")
    e.add_argument("--base", nargs="+", default=None, metavar="CHECKPOINT",
                   help="GR00T N1.7 and/or pi0.5 checkpoint directories: every variant is "
                   "fine-tuned on each (the VLM frozen; the checkpoint's recipe unless --lr), "
                   "and the report compares the backbones (default: the embedded stand-in)")
    e.add_argument("--embodiment", default="unitree_g1_sonic",
                   help="GR00T: the embodiment tag of --base whose projector row is read")
    e.add_argument("--record-seed", type=bounded_int(0), default=None,
                   help="first expert seed of the recorded demonstrations (default 0)")
    e.add_argument("--dart-noise", type=finite_float(0.0), default=None, metavar="SIGMA",
                   help="record DART recovery demonstrations for every task: noise of this std "
                   "(command units) in what the expert executes, its clean decision recorded "
                   "(default: 0, but Table Sweeping and Cleanup 0.02 and Hugging 0.1 in the "
                   "medium and full profiles)")
    e.add_argument("--deadband", type=finite_float(0.0), default=None, metavar="COUNTS",
                   help="skin deadband the policies are trained with, in counts after baseline "
                   "removal (default: the paper's 2; a probe where the skin's noise passes it)")
    e.add_argument("--workers", type=bounded_int(1), default=2, help="parallel rollout processes")
    e.add_argument("--no-traces", action="store_true", help="do not keep per-rollout skin "
                   "traces (no contact-dynamics plots or body maps)")
    e.add_argument("--quiet", action="store_true", help="no progress bars")
    e.set_defaults(func=cmd_experiment)

    r = sub.add_parser("report", help="tables (Markdown) and figures (PNG) from results files",
                       formatter_class=fmt)
    r.add_argument("results", nargs="+", help="results.jsonl file(s)")
    r.add_argument("--out", default=None, help="folder (default: next to the first file)")
    r.add_argument("--datasets", nargs="*", default=None, help="LeRobot datasets for the "
                   "demonstration statistics table")
    r.add_argument("--no-figures", action="store_true", help="tables only")
    r.set_defaults(func=cmd_report)

    c = sub.add_parser("contact", help="plot a sleeve's response y(t) (the right arm by "
                       "default) of rollout traces (.npz) or dataset episodes (DIR@EPISODE)",
                       formatter_class=fmt)
    c.add_argument("sources", nargs="+", metavar="SOURCE",
                   help="a rollout trace (.npz) or a dataset episode as DIR@EPISODE")
    c.add_argument("--out", default="contact.png", help="figure to write (PNG), or a directory "
                   "to write contact_<task>.png into")
    c.add_argument("--device", default=None,
                   help="skin device whose response y(t) is plotted (default: the task's: the "
                   "torso for Back-Tap, else the right sleeve)")
    c.add_argument("--align-to", default=None, help="event name at t = 0, e.g. handover")
    c.set_defaults(func=cmd_contact)
