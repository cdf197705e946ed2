"""Simulator throughput: simulated seconds per wall second with and without skin and camera,
the skin's overhead as a ratio to bare physics, and demonstrations per minute per task.

Configurations are interleaved round by round (this machine is noisy) and each figure is the
median over rounds. "Bare" runs the same task script, expert and decoder without the skin
sensors (the torso keeps its capsule collider then, so episodes may end at other times); the
skin ratio is therefore taken per simulated second: rate(bare) / rate(skin). Demonstrations
per minute assume one simulator per core (`--workers`) and include the 10 Hz stereo camera
the recordings carry.

usage: python benchmarks/bench_sim.py [--rounds 3] [--tasks backtap sweeping ...]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("MUJOCO_GL", "egl")

from univlat.sim.env import G1SkinEnv, SimSettings
from univlat.sim.rollout import ExpertController, run_episode
from univlat.sim.tasks import TASKS, make_task

CONFIGS = {
    "bare physics": {"skin": False, "camera": False},
    "skin": {"skin": True, "camera": False},
    "skin + camera 10 Hz": {"skin": True, "camera": True, "camera_every": 5},
    "skin + camera 50 Hz": {"skin": True, "camera": True, "camera_every": 1},
}


def episode_rate(task: str, config: dict, seed: int) -> tuple[float, float]:
    """(simulated seconds, wall seconds) of one expert episode."""
    env = G1SkinEnv(make_task(task), SimSettings(**config))
    t0 = time.perf_counter()
    rec = run_episode(env, ExpertController(), seed)
    wall = time.perf_counter() - t0
    env.close()
    return rec.steps / 50, wall


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--tasks", nargs="+", default=list(TASKS))
    p.add_argument("--workers", type=int, default=2, help="simulators in parallel (cores)")
    p.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    args = p.parse_args()
    print(f"{'task':9s} {'configuration':22s} {'sim s / wall s':>14s} {'wall s / ep':>11s}")
    for task in args.tasks:
        walls: dict[str, list[float]] = {c: [] for c in args.configs}
        sims: dict[str, list[float]] = {c: [] for c in args.configs}
        for r in range(args.rounds):
            for name in args.configs:
                sim, wall = episode_rate(task, CONFIGS[name], seed=r)
                walls[name].append(wall)
                sims[name].append(sim)
        med = {c: statistics.median(walls[c]) for c in args.configs}
        rate = {c: statistics.median(s / w for s, w in zip(sims[c], walls[c], strict=True))
                for c in args.configs}
        for c in args.configs:
            print(f"{task:9s} {c:22s} {rate[c]:14.1f} {med[c]:11.2f}")
        if "bare physics" in rate and "skin" in rate:
            # per simulated second: without the skin an episode may end earlier (or later)
            print(f"{task:9s} skin overhead: {rate['bare physics'] / rate['skin']:.2f}x bare "
                  f"physics per simulated second (goal <= 1.25x)")
        if "skin + camera 10 Hz" in med:
            per_min = 60.0 * args.workers / med["skin + camera 10 Hz"]
            print(f"{task:9s} demonstrations per minute ({args.workers} workers, camera 10 Hz): "
                  f"{per_min:.1f}")


if __name__ == "__main__":
    main()
