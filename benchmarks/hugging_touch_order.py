"""Which skin lights first in a Hugging episode, in the demonstrations and in a policy's rollouts.

The expert walks until its chest touches the person, then closes its arms: in a demonstration
the torso garment lights before either sleeve. A policy that closes its arms before its chest
has touched is timing the close from what it sees, not feeling the arrival. Per episode this
prints when each skin region first reads `--counts` above its first frames' median (raw
counts; the sensor's noise is 1 count, the preprocessing's deadband 2), and

- for a recording: the expert's forward speed label at the chest's first light and how long
  it had been at or below 0.03 m/s before it (the creep a policy must reproduce);
- for an evaluation directory with traces (`univlat experiment` / `sim eval` keep them): how
  far the base walked and the rollout's verdict.

    python benchmarks/hugging_touch_order.py demos runs/hug/data/hugging
    python benchmarks/hugging_touch_order.py rollouts runs/hug/eval/hugging/tactile_no_pred/seed42
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

REGIONS = ("torso", "left_arm", "right_arm")
CREEP_MS = 0.03  # m/s: at or below this the walk is creeping


def first_light(raw: np.ndarray, counts: float, baseline_frames: int = 10) -> int | None:
    """Index of the first frame whose largest taxel reads `counts` above the episode's first
    frames' median, or None. raw: (T, C) counts."""
    x = np.asarray(raw, float)
    lit = np.nonzero((x - np.median(x[:baseline_frames], 0)).max(1) > counts)[0]
    return int(lit[0]) if len(lit) else None


def _fmt(i: int | None, hz: float) -> str:
    return f"{i / hz:6.2f}" if i is not None else "  never"


def demos(dataset: str, counts: float) -> None:
    from univlat.data.lerobot import LeRobotDataset
    from univlat.sim.decoder import BASE_SCALE, token_to_command

    ds = LeRobotDataset(dataset)
    hz = float(ds.info["fps"])
    keys = [f"observation.tactile.{r}" for r in REGIONS] + ["action.motion_token"]
    print("episode  torso (s)  left (s)  right (s)  speed at chest (m/s)  creeping before (s)")
    chest_first, creep = 0, []
    for e in range(len(ds.episodes)):
        a = ds.load_episode(e, keys)
        lit = [first_light(a[f"observation.tactile.{r}"], counts) for r in REGIONS]
        sleeves = [i for i in lit[1:] if i is not None]
        first = lit[0] is not None and all(lit[0] < i for i in sleeves)
        chest_first += first
        speed, slow = float("nan"), float("nan")
        if lit[0] is not None:
            vx = np.array([token_to_command(t)[0] * BASE_SCALE[0]
                           for t in a["action.motion_token"][: lit[0] + 1]])
            fast = np.nonzero(vx > CREEP_MS)[0]
            speed = float(vx[-1])
            slow = (lit[0] - fast[-1]) / hz if len(fast) else lit[0] / hz
            if first:
                creep.append(slow)
        print(f"{e:7d}  {_fmt(lit[0], hz)}  {_fmt(lit[1], hz)}  {_fmt(lit[2], hz)}  "
              f"{speed:20.3f}  {slow:19.2f}")
    print(f"chest lit before both sleeves in {chest_first} of {len(ds.episodes)}; "
          f"there, creeping for a median {np.median(creep) if creep else float('nan'):.2f} s")


def rollouts(eval_dir: str, counts: float) -> None:
    root = Path(eval_dir)
    verdicts = {}
    for line in (root / "episodes.jsonl").read_text().splitlines():
        row = json.loads(line)
        verdicts[int(row["seed"])] = row
    traces = sorted((root / "traces").glob("episode_*.npz"))
    if not traces:
        raise SystemExit(f"{root / 'traces'}: no traces (was the run made with --no-traces?)")
    print("seed     torso (s)  left (s)  right (s)  walked (m)  verdict")
    chest_first = 0
    for path in traces:
        z = np.load(path)
        seed = int(path.stem.split("_")[1])
        hz = 1.0 / float(np.median(np.diff(z["time"])))
        lit = [first_light(z[f"tactile.{r}"], counts) for r in REGIONS]
        sleeves = [i for i in lit[1:] if i is not None]
        chest_first += lit[0] is not None and all(lit[0] < i for i in sleeves)
        walked = float(np.ptp(z["base_pose"][:, 0]))
        reason = verdicts.get(seed, {}).get("reason", "?")
        print(f"{seed:7d}  {_fmt(lit[0], hz)}  {_fmt(lit[1], hz)}  {_fmt(lit[2], hz)}  "
              f"{walked:10.2f}  {reason[:70]}")
    print(f"chest lit before both sleeves in {chest_first} of {len(traces)}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="what", required=True)
    d = sub.add_parser("demos", help="a Hugging recording (LeRobot dataset)")
    d.add_argument("dataset")
    r = sub.add_parser("rollouts", help="an evaluation directory with traces/")
    r.add_argument("eval_dir")
    for s in (d, r):
        s.add_argument("--counts", type=float, default=8.0,
                       help="raw counts above the first frames' median that count as lit")
    a = p.parse_args()
    if a.what == "demos":
        demos(a.dataset, a.counts)
    else:
        rollouts(a.eval_dir, a.counts)


if __name__ == "__main__":
    main()
