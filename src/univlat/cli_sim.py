"""`univlat sim record|eval|tasks` and `univlat bench`: the simulated G1 benchmark."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from univlat.cli_args import TASK_NAMES, size_arg
from univlat.cli_viz import add_viz_options, live_viz_sink


def cmd_record(args: argparse.Namespace) -> int:
    from univlat.sim.record import RecordSettings, record_dataset

    summary = record_dataset(args.out, RecordSettings(
        task=args.task, episodes=args.episodes, seed=args.seed, workers=args.workers,
        camera_size=args.camera_size, codec=args.codec, progress=not args.quiet,
        dart_noise=args.dart_noise, dart_tau=args.dart_tau))
    print(f"{args.out}: {summary['kept']} demonstrations of {args.task} "
          f"({len(summary['rejected'])} expert failures skipped)")
    return 0


def _episode_viz(args: argparse.Namespace):
    """The factory of each episode's rerun observer, if --viz asked for one."""
    import functools

    sink = live_viz_sink(args)
    if sink is None:
        return None
    from univlat.viz.live import SimEpisodeViz

    return functools.partial(SimEpisodeViz, sink, args.episodes > 1)


def cmd_eval(args: argparse.Namespace) -> int:
    from univlat.cli_args import checkpoint_dir
    from univlat.sim.evaluate import BUILTIN, EvalSettings, evaluate

    policy = args.policy if args.policy in BUILTIN else str(checkpoint_dir(args.policy,
                                                                           "--policy"))
    out = Path(args.out or f"runs/eval/{args.task}/{Path(args.policy).name}")
    summary = evaluate(policy, out, EvalSettings(
        task=args.task, episodes=args.episodes, seed=args.seed, workers=args.workers,
        execute=args.execute, camera_size=args.camera_size, progress=not args.quiet,
        dart_noise=args.dart_noise, viz=_episode_viz(args)))
    print(f"{args.task} / {args.policy}: success {summary['successes']}/{summary['episodes']} "
          f"({100 * summary['success_rate']:.0f} %), stage score {summary['stage_score']:.1f}")
    for reason in summary["failure_reasons"]:
        print(f"  failure: {reason}")
    print(f"log: {out / 'episodes.jsonl'}" + (f", strip: {summary['strip']}"
                                             if "strip" in summary else ""))
    return 0


def cmd_drift(args: argparse.Namespace) -> int:
    from univlat.eval.drift import (
        demo_pose_tracks,
        demo_states,
        drift_report,
        format_drift,
        plot_drift,
        rollout_states,
    )

    rollouts = rollout_states(args.eval)
    if not rollouts:
        raise SystemExit(f"{args.eval}: no rollout traces with states (traces/episode_*.npz "
                         "holding 'state'); evaluate with traces, e.g. `univlat experiment`")
    rep = drift_report(demo_states(args.data), rollouts, demo_pose_tracks(args.data),
                       hold_s=args.hold)
    print(format_drift(rep))
    out = Path(args.out or Path(args.eval) / "drift.png")
    print(f"figure: {plot_drift(rep, out, args.title or drift_title(Path(args.eval)))}")
    return 0


def drift_title(eval_dir: Path) -> str:
    """What was rolled out: the task, the checkpoint's run (variant/seed) and the success
    count, from the evaluation's summary; the folder's name if it has none."""
    try:
        summary = json.loads((eval_dir / "summary.json").read_text())
    except (OSError, ValueError):
        return f"{eval_dir.name}: state drift"
    run = Path(str(summary.get("policy", ""))).parent
    who = "/".join(run.parts[-2:]) if len(run.parts) >= 2 else str(summary.get("policy", ""))
    return (f"{summary.get('task', '?')}, {who}: state drift "
            f"({summary.get('successes', '?')}/{summary.get('episodes', '?')} successful)")


def cmd_touch(args: argparse.Namespace) -> int:
    from univlat.sim.touch_audit import audit_expert, format_audit

    print(format_audit(audit_expert(args.task, args.seeds, args.others, args.counts)))
    return 0


def cmd_tasks(args: argparse.Namespace) -> int:
    from univlat.sim.tasks import make_task

    for name in TASK_NAMES:
        task = make_task(name)
        print(f"{name:9s} {task.duration_s:5.0f} s  {task.instruction}")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from univlat.eval.benchmark import BenchmarkSettings, format_success_table, run_benchmark

    kw = {"out_dir": Path(args.out), "workers": args.workers, "progress": not args.quiet}
    for key in ("tasks", "variants", "demos", "eval_episodes", "steps", "batch_size",
                "record_seed"):
        value = getattr(args, key)
        if value is not None:
            kw[key] = tuple(value) if isinstance(value, list) else value
    s = BenchmarkSettings.full(**kw) if args.full else BenchmarkSettings(**kw)
    records = run_benchmark(s)
    print(format_success_table(records, s.variants))
    print(f"timings (s): {json.dumps(s.timings)}")
    print(f"results: {s.out_dir / 'results.md'}")
    return 0


def add_sim_commands(sub: argparse._SubParsersAction, variants: tuple[str, ...]
                     ) -> argparse._SubParsersAction:
    """`sim record|eval|tasks` and `bench`; returns the `sim` subcommands, so the deployment
    commands can add `sim robot` beside them."""
    from univlat.cli_args import HelpFormatter, add_scale_options, bounded_int, finite_float

    fmt = HelpFormatter
    sim = sub.add_parser("sim", help="the simulated G1 with whole-body skin (MuJoCo)")
    ssub = sim.add_subparsers(dest="sim_command", required=True)

    r = ssub.add_parser("record", help="record scripted expert demonstrations as a LeRobot "
                        "dataset (the keys of a real G1 recording)", formatter_class=fmt)
    r.add_argument("--task", required=True, choices=TASK_NAMES, help="which task to record")
    r.add_argument("--episodes", type=bounded_int(1), default=20,
                   help="successful demonstrations to keep")
    r.add_argument("--out", required=True, help="dataset directory (must not exist)")
    r.add_argument("--seed", type=int, default=0, help="first episode seed")
    r.add_argument("--workers", type=bounded_int(1), default=2,
                   help="parallel simulator processes")
    r.add_argument("--camera-size", type=size_arg, default=(64, 64), metavar="HxW",
                   help="size of each of the two head-camera views")
    r.add_argument("--codec", default="libsvtav1", help="video codec (libsvtav1, libx264)")
    r.add_argument("--dart-noise", type=float, default=0.0, metavar="SIGMA",
                   help="DART recovery demonstrations: the expert executes its decision plus "
                   "slowly varying noise of this std (command units, each in [-1, 1]; e.g. "
                   "0.05) while its clean decision is recorded (0: the expert as it is)")
    r.add_argument("--dart-tau", type=float, default=0.5, metavar="S",
                   help="correlation time of the DART noise (s)")
    r.add_argument("--quiet", action="store_true", help="no progress bars")
    r.set_defaults(func=cmd_record)

    e = ssub.add_parser("eval", help="closed-loop success rate of a checkpoint (or of a "
                        "built-in controller: expert, stand, walk, random)", formatter_class=fmt)
    e.add_argument("--policy", required=True, help="checkpoint directory or expert|"
                   "expert-chunked|expert-dart|stand|walk|random (expert-chunked: the expert "
                   "deciding once per --execute tokens, as a policy plays its chunks; "
                   "expert-dart: the expert under --dart-noise, as a DART recording runs it)")
    e.add_argument("--task", required=True, choices=TASK_NAMES, help="which task to run")
    e.add_argument("--episodes", type=bounded_int(1), default=10, help="closed-loop rollouts")
    e.add_argument("--seed", type=int, default=100_000, help="first evaluation seed")
    e.add_argument("--workers", type=bounded_int(1), default=2,
                   help="parallel simulator processes")
    e.add_argument("--execute", type=bounded_int(1), default=None,
                   help="tokens played per predicted chunk (default: the task's: 16, Hugging "
                   "2, Cleanup 8, the most at which its expert deciding per chunk succeeds)")
    e.add_argument("--camera-size", type=size_arg, default=(64, 64), metavar="HxW",
                   help="size of each camera view (the checkpoint's training size)")
    e.add_argument("--dart-noise", type=float, default=0.05, metavar="SIGMA",
                   help="expert-dart: noise std in command units")
    e.add_argument("--out", default=None, help="log directory (default: runs/eval/TASK/POLICY)")
    add_viz_options(e)
    e.add_argument("--quiet", action="store_true", help="no progress bars")
    e.set_defaults(func=cmd_eval)

    d = ssub.add_parser("drift", help="where rollouts leave the demonstrations' state "
                        "distribution: distance of each rollout frame's proprio to the nearest "
                        "demonstration frame, against the demonstrations' own spread; a table "
                        "and a figure", formatter_class=fmt)
    d.add_argument("--data", required=True, help="the demonstrations (a LeRobot dataset)")
    d.add_argument("--eval", required=True, help="an evaluation directory with traces "
                   "(episodes.jsonl, traces/episode_*.npz)")
    d.add_argument("--hold", type=float, default=1.0, metavar="S",
                   help="a rollout leaves once above the threshold this long")
    d.add_argument("--out", default=None, help="figure path (default: EVAL/drift.png)")
    d.add_argument("--title", default=None, help="figure title")
    d.set_defaults(func=cmd_drift)

    c = ssub.add_parser("touch", help="which of a task's contacts the skin can feel: the "
                        "expert's contact force per robot body, and whether that body's skin "
                        "is lit", formatter_class=fmt)
    c.add_argument("--task", choices=TASK_NAMES, required=True, help="which task's expert")
    c.add_argument("--seeds", type=bounded_int(0), nargs="+", default=[0, 1, 2, 3, 4],
                   help="expert episodes to run")
    c.add_argument("--with", dest="others", nargs="+", default=(), metavar="BODY",
                   help="only contacts with these bodies of the scene (default: anything but "
                   "the robot and the floor)")
    c.add_argument("--counts", type=finite_float(0.0), default=8.0,
                   help="counts above an episode's first frame that mark a felt touch; 8 is "
                   "8x the skin's noise std, 0.2 N")
    c.set_defaults(func=cmd_touch)

    t = ssub.add_parser("tasks", help="list the tasks")
    t.set_defaults(func=cmd_tasks)

    b = sub.add_parser("bench", help="the quick benchmark: record Back-Tap demonstrations, train "
                       "no_tactile / tactile_no_pred / univlat, evaluate in closed loop",
                       formatter_class=fmt)
    b.add_argument("--out", default="runs/bench", help="output directory (resumes if present)")
    b.add_argument("--full", action="store_true", help="all five tasks and the four main "
                   "variants at a larger scale (hours on a CPU)")
    b.add_argument("--tasks", nargs="+", choices=TASK_NAMES, default=None,
                   help="tasks to run (default: backtap; with --full all five)")
    b.add_argument("--variants", nargs="+", choices=variants, default=None, metavar="VARIANT",
                   help="variants to train, any of: " + ", ".join(variants) + " (default: "
                   "no_tactile tactile_no_pred univlat; with --full the four main ones)")
    b.add_argument("--eval-episodes", type=bounded_int(1), default=None,
                   help="rollouts per variant (default: quick 10, full 20)")
    add_scale_options(b)
    b.add_argument("--workers", type=bounded_int(1), default=2,
                   help="parallel simulator processes")
    b.add_argument("--record-seed", type=bounded_int(0), default=None,
                   help="first expert seed of the recorded demonstrations (default 0); the "
                   "verdict's spread over recordings is measured with it")
    b.add_argument("--quiet", action="store_true", help="no progress bars")
    b.set_defaults(func=cmd_bench)
    return ssub
