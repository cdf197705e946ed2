"""Cleanup's carry: does a trained policy stop its turn to the bin where the expert stops?

Reads an experiment's Cleanup rows (their rollout traces hold the true base pose at 50 Hz)
and the recording's pose tracks (10 Hz), aligns every path at the moment its heading passes
10 deg beyond the hug heading (+y, where the turn to the bin begins), and prints, per lifted
rollout, how nearly it stopped 4-8 s later (where the expert stops), the turn reached 8 s and
10 s later, the turn rate over the rest of the rollout, the turn at its end and the outcome;
with --out it draws yaw against time (the first --until s), the demonstrations in grey and
the bin's heading once and twice round dotted.

    python benchmarks/cleanup_carry_turn.py runs/cleanup-14400/results.jsonl \\
        --data runs/cleanup-14400/data/cleanup --out benchmarks/figures/cleanup_carry_turn.png
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

HUG_HEADING = math.pi / 2  # the expert hugs the box facing +y
START_PAST = math.radians(10.0)
BIN_TURN_DEG = 145.0  # where the demonstrations stop: the bin's heading from the hug heading


def turn_from_start(yaw: np.ndarray, hz: float) -> tuple[np.ndarray, np.ndarray] | None:
    """(t, turn) of a heading track from where it first passes 10 deg beyond the hug heading
    (time in s from there, turn in deg from the hug heading); None if it never does."""
    yaw = np.unwrap(np.asarray(yaw, float))
    past = np.flatnonzero(yaw > HUG_HEADING + START_PAST)
    if not len(past):
        return None
    i = int(past[0])
    return (np.arange(len(yaw) - i) / hz, np.degrees(yaw[i:] - HUG_HEADING))


def _at(t: np.ndarray, turn: np.ndarray, s: float) -> float:
    return float(turn[min(np.searchsorted(t, s), len(turn) - 1)])


def slowest(t: np.ndarray, turn: np.ndarray, t0: float, t1: float) -> float:
    """Lowest turn rate (deg/s, over 0.5 s windows) between t0 and t1: how nearly it stopped."""
    grid = np.arange(t0, t1 + 1e-9, 0.5)
    at = np.array([_at(t, turn, s) for s in grid])
    return float((np.diff(at) / 0.5).min())


def rate_after(t: np.ndarray, turn: np.ndarray, t0: float) -> float:
    """Mean turn rate (deg/s) after t0: about 0 for a rollout that stopped, else its spin."""
    late = t > t0
    return float(np.polyfit(t[late], turn[late], 1)[0]) if late.sum() > 10 else 0.0


def lifted_rollouts(results: Path) -> list[dict]:
    rows = [json.loads(line) for line in results.read_text().splitlines() if line.strip()]
    out = []
    for r in rows:
        if r.get("task") != "cleanup" or not r.get("stages", {}).get("lift"):
            continue
        trace = Path(r.get("trace", ""))
        if not trace.is_file():
            continue
        with np.load(trace) as z:
            track = turn_from_start(z["base_pose"][:, 2], hz=50.0)
        if track is not None:
            out.append({**r, "t": track[0], "turn": track[1]})
    return out


def demo_turns(data: Path) -> list[tuple[np.ndarray, np.ndarray]]:
    meta = json.loads((data / "meta" / "sim_recording.json").read_text())
    hz = float(meta.get("pose_track_hz", 10))
    tracks = (turn_from_start(np.asarray(e["base_pose"])[:, 2], hz) for e in meta["episodes"])
    return [t for t in tracks if t is not None]


def plot(rollouts: list[dict], demos: list, path: Path, until: float = 40.0) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from univlat.eval.tables import VARIANT_TITLES

    fig, ax = plt.subplots(figsize=(9, 4.8))
    for t, turn in demos:
        ax.plot(t, turn, color="0.75", lw=1.0)
    colors = dict(zip(VARIANT_TITLES, plt.rcParams["axes.prop_cycle"].by_key()["color"],
                      strict=False))
    for r in rollouts:
        ax.plot(r["t"], r["turn"], color=colors.get(r["variant"], "k"), lw=1.3,
                ls="-" if r["success"] else "--")
    handles = [plt.Line2D([], [], color="0.75", label=f"demonstrations ({len(demos)})")]
    for v in dict.fromkeys(r["variant"] for r in rollouts):
        handles.append(plt.Line2D([], [], color=colors.get(v, "k"),
                                  label=VARIANT_TITLES.get(v, v)))
    handles += [plt.Line2D([], [], color="k", label="success"),
                plt.Line2D([], [], color="k", ls="--", label="failure")]
    ax.legend(handles=handles, fontsize=8, loc="upper left")
    ax.set_xlim(-1, until)
    shown = [r["turn"][r["t"] <= until].max() for r in rollouts]
    ax.set_ylim(0, max([720.0, *shown]) + 20)
    for k in range(1, int(ax.get_ylim()[1] // 360) + 1):  # the bin's heading, k times round
        ax.axhline(BIN_TURN_DEG + 360 * k, color="0.5", lw=0.9, ls=":")
    ax.set_xlabel("time since the turn to the bin began (s)")
    ax.set_ylabel("turned from the hug heading (deg)")
    ax.set_title(f"Cleanup carry: the turn to the bin, {len(rollouts)} lifted rollouts")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", type=Path, help="an experiment's results.jsonl (traced rows)")
    ap.add_argument("--data", type=Path, help="the Cleanup recording, for the expert's turns")
    ap.add_argument("--out", type=Path, help="PNG to draw")
    ap.add_argument("--until", type=float, default=40.0, help="s of the turn the figure shows")
    args = ap.parse_args()
    rollouts = lifted_rollouts(args.results)
    demos = demo_turns(args.data) if args.data else []
    if demos:
        stops = [_at(t, turn, 10.0) for t, turn in demos]
        print(f"demonstrations: {len(demos)}, turned {min(stops):.0f}-{max(stops):.0f} deg "
              f"10 s after the turn began")
    print("variant                 episode  slowest 4-8 s  8 s   10 s  rate after 20 s  "
          "at the end      success  reason")
    for r in rollouts:
        t, turn = r["t"], r["turn"]
        print(f"{r['variant']:22s}  {r['episode']}  {slowest(t, turn, 4.0, 8.0):6.1f} deg/s  "
              f"{_at(t, turn, 8):4.0f}  {_at(t, turn, 10):4.0f}  {rate_after(t, turn, 20.0):6.1f}"
              f" deg/s  {turn[-1]:5.0f} deg {t[-1]:3.0f} s  {r['success']!s:5s}    "
              f"{r['reason'][:40]}")
    if args.out:
        print(plot(rollouts, demos, args.out, args.until))


if __name__ == "__main__":
    main()
