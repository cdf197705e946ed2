"""Cleanup trained on DART demonstrations with overturns: does the carry's turn then stop?

Trained policies turn to the bin the right way, slow at its heading and then turn on
(`benchmarks/cleanup_carry_turn.py`); the demonstrations never show the robot past that
heading. This runs `univlat experiment` on Cleanup with `ComposedCleanup.overturn` set for
the recording: in a share of the DART episodes, after a drawn pause once the expert has
stopped turning, the executed turn runs on for a drawn time at a drawn rate while the labels
turn back. Everything after the recording (training, rollouts, results) is the experiment's.
The defaults are the task's own setting, the medium profile's recording since 2026-12-25;
the options try others.

    python benchmarks/cleanup_overturn_probe.py --out runs/cleanup-overturn \\
        --variants tactile_no_pred --steps 14400 [--share 0.5 --pause 0 1.5 \\
        --overrun 0.5 3 --rate 0.15 0.35]

The recording is made in this process (one worker: a spawned pool would not see the
setting); its metadata names the setting, and a run that asks for another one does not reuse
it (`check_recording`).
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="experiment directory (resumes)")
    ap.add_argument("--variants", nargs="+", default=["tactile_no_pred"])
    ap.add_argument("--steps", type=int, default=14400)
    ap.add_argument("--demos", type=int, default=20)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seeds", nargs="+", type=int, default=[42])
    ap.add_argument("--share", type=float, default=0.5, help="share of episodes overturned")
    ap.add_argument("--pause", nargs=2, type=float, default=(0.0, 1.5), metavar=("MIN", "MAX"),
                    help="s after the expert stops turning before the overturn")
    ap.add_argument("--overrun", nargs=2, type=float, default=(0.5, 3.0),
                    metavar=("MIN", "MAX"), help="s the overturn lasts")
    ap.add_argument("--rate", nargs=2, type=float, default=(0.15, 0.35), metavar=("MIN", "MAX"),
                    help="rad/s of the overturn (the way the expert turned)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: "
                        "%(message)s", datefmt="%H:%M:%S")

    from univlat.eval.experiment import Cell, ExperimentSettings, run_experiment
    from univlat.sim.tasks.cleanup import ComposedCleanup
    from univlat.sim.tasks.overturn import Overturn

    overturn = Overturn(args.share, tuple(args.pause), tuple(args.overrun), tuple(args.rate))
    ComposedCleanup.overturn = overturn
    cells = tuple(Cell("cleanup", v, s, args.episodes) for v in args.variants
                  for s in args.seeds)
    s = ExperimentSettings(out_dir=args.out, cells=cells, demos=args.demos, steps=args.steps,
                           dart_noise=0.02, workers=1)
    results = run_experiment(s)
    print(f"timings (s): {json.dumps(s.timings)}\nresults: {results.path}")


if __name__ == "__main__":
    main()
