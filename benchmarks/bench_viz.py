"""What the rerun views cost: one simulated episode with and without live logging
(`univlat sim eval --viz-save`), run back to back, and a recorded episode logged from its
dataset (`univlat viz --save`), frames per second.

    MUJOCO_GL=egl python benchmarks/bench_viz.py [--task backtap] [--seed 100000]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from univlat.sim.env import G1SkinEnv
from univlat.sim.record import RecordSettings, record_dataset
from univlat.sim.rollout import ExpertController, run_episode
from univlat.sim.tasks import make_task
from univlat.viz.dataset_view import log_dataset_episode
from univlat.viz.live import SimEpisodeViz


def _episode(task: str, seed: int, observer=None) -> tuple[float, int]:
    env = G1SkinEnv(make_task(task))
    t0 = time.perf_counter()
    rec = run_episode(env, ExpertController(), seed, observer=observer)
    wall = time.perf_counter() - t0
    env.close()
    return wall, rec.steps


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="backtap")
    p.add_argument("--seed", type=int, default=100_000)
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        bare, steps = _episode(args.task, args.seed)
        live, _ = _episode(args.task, args.seed, SimEpisodeViz({"save": str(tmp / "live.rrd")}))
        size = (tmp / "live.rrd").stat().st_size / 1e6
        print(f"{args.task} episode of {steps} steps: {bare:.1f} s bare, {live:.1f} s with live "
              f"logging ({live / bare:.2f}x; {size:.1f} MB .rrd)")
        data = tmp / "data"
        record_dataset(data, RecordSettings(task=args.task, episodes=1, seed=0, workers=1,
                                            progress=False))
        t0 = time.perf_counter()
        summary = log_dataset_episode(data, 0, save=tmp / "ep.rrd", progress=False)
        wall = time.perf_counter() - t0
        print(f"univlat viz of a recorded episode: {summary['frames']} frames in {wall:.1f} s "
              f"({summary['frames'] / wall:.0f} frames/s, the 3-D body included; "
              f"{(tmp / 'ep.rrd').stat().st_size / 1e6:.1f} MB .rrd)")


if __name__ == "__main__":
    main()
