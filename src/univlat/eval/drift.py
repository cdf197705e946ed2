"""Where a policy's rollouts leave the demonstrations' state distribution (issue 14, step 1).

A behaviour-cloned policy is only trained on the states its demonstrations visit; once a
rollout drifts off them its errors compound (covariate shift). This measures the drift with
what a policy itself sees, so it applies to a real robot's data as well: the proprio vector
(`observation.state`), z-scored by the demonstrations' statistics, and for every rollout
frame its distance to the nearest demonstration frame. The demonstrations' own spread is the
reference: each demonstration frame's distance to the nearest frame of the *other*
demonstrations (leave one episode out); its 95th percentile is the in-distribution threshold.
A rollout "leaves" at the first moment it stays above that threshold for `hold_s`.

In simulation the true base path (privileged, never a policy input) is drawn beside it from
the recording's 10 Hz pose track and the rollout traces.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

STATE_KEY = "observation.state"
SAMPLE_HZ = 10  # frames compared per second (50 Hz data subsampled)
TRACE_HZ = 50  # rollout traces hold one state per control step
STD_FLOOR = 0.05  # rad for joints (gravity is unitless), about 3 deg: a dim the
# demonstrations barely move (a servoed pelvis's gravity, a joint held still) would otherwise
# make a 0.01 rad deviation look like a thousand standard deviations


@dataclass
class RolloutDrift:
    seed: int
    success: bool
    reason: str
    time: np.ndarray  # (S,) s
    distance: np.ndarray  # (S,) z-scored distance to the nearest demonstration frame
    leaves_at: float | None  # s; None if it never leaves
    # the state dims farthest off the nearest demonstration frame when it leaves (or at its
    # farthest, if it never does), largest first: which joints took it off the data
    off_dims: list[tuple[int, float]]
    base_pose: np.ndarray | None  # (S', 3) true x, y, yaw at 50 Hz, if traced


@dataclass
class DriftReport:
    threshold: float
    demo_time: list[np.ndarray]  # per demonstration (S,)
    demo_distance: list[np.ndarray]  # leave-one-out distances, per demonstration
    demo_poses: list[np.ndarray]  # (S, 3) at 10 Hz; [] when the recording has no track
    rollouts: list[RolloutDrift]


def nearest(x: np.ndarray, bank: np.ndarray, block: int = 512
            ) -> tuple[np.ndarray, np.ndarray]:
    """(N, D), (M, D) -> (N,) Euclidean distance of each row of x to its nearest bank row,
    and (N,) that row's index."""
    dist, idx = np.empty(len(x), np.float32), np.empty(len(x), np.int64)
    bank_sq = (bank * bank).sum(1)
    for i in range(0, len(x), block):
        xb = x[i:i + block]
        d2 = (xb * xb).sum(1)[:, None] - 2.0 * xb @ bank.T + bank_sq[None, :]
        idx[i:i + block] = d2.argmin(1)
        dist[i:i + block] = np.sqrt(np.maximum(d2.min(1), 0.0))
    return dist, idx


def nearest_distance(x: np.ndarray, bank: np.ndarray, block: int = 512) -> np.ndarray:
    return nearest(x, bank, block)[0]


def _scaler(demos: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Mean and floored std of the demonstration frames."""
    allv = np.concatenate(demos)
    return allv.mean(0), np.maximum(allv.std(0), STD_FLOOR)


def demo_states(data: str | Path) -> list[np.ndarray]:
    """Per demonstration episode, the proprio at `SAMPLE_HZ`."""
    from univlat.data.lerobot import LeRobotDataset

    ds = LeRobotDataset(data)
    step = max(1, ds.fps // SAMPLE_HZ)
    return [ds.load_episode(i, [STATE_KEY])[STATE_KEY][::step].astype(np.float32)
            for i in range(len(ds.episodes))]


def demo_pose_tracks(data: str | Path) -> list[np.ndarray]:
    meta = Path(data) / "meta" / "sim_recording.json"
    if not meta.is_file():
        return []
    eps = json.loads(meta.read_text()).get("episodes", [])
    return [np.asarray(e["base_pose"], np.float32) for e in eps if e.get("base_pose")]


def rollout_states(eval_dir: str | Path) -> list[dict]:
    """Traced rollouts of an evaluation directory: seed, outcome, and the per-step proprio
    and base pose the traces hold (traces written before they held them are skipped)."""
    eval_dir = Path(eval_dir)
    rows = {}
    log = eval_dir / "episodes.jsonl"
    if log.is_file():
        for line in log.read_text().splitlines():
            if line.strip():
                r = json.loads(line)
                rows[int(r["seed"])] = r
    out = []
    for path in sorted((eval_dir / "traces").glob("episode_*.npz")):
        seed = int(path.stem.split("_")[1])
        with np.load(path) as z:
            if "state" not in z.files:
                continue
            out.append({"seed": seed, "state": z["state"].astype(np.float32),
                        "base_pose": z["base_pose"] if "base_pose" in z.files else None,
                        "success": bool(rows.get(seed, {}).get("success", False)),
                        "reason": str(rows.get(seed, {}).get("reason", ""))})
    return out


def leave_time(time: np.ndarray, distance: np.ndarray, threshold: float,
               hold_s: float = 1.0) -> float | None:
    """First time the distance stays above `threshold` for at least `hold_s` (or to the end
    of the rollout, if it ends sooner)."""
    above = distance > threshold
    need = max(1, round(hold_s * SAMPLE_HZ))
    run = 0
    for i, a in enumerate(above):
        run = run + 1 if a else 0
        if run >= need or (run and i == len(above) - 1):  # long enough, or above to the end
            return float(time[i + 1 - run])
    return None


def drift_report(demos: list[np.ndarray], rollouts: list[dict], demo_poses=(),
                 hold_s: float = 1.0, quantile: float = 0.95) -> DriftReport:
    if len(demos) < 2:
        raise ValueError(f"drift: at least 2 demonstrations needed for the leave-one-out "
                         f"reference, got {len(demos)}")
    mean, std = _scaler(demos)
    z = [(d - mean) / std for d in demos]
    loo = []
    for i, zi in enumerate(z):
        bank = np.concatenate([zj for j, zj in enumerate(z) if j != i])
        loo.append(nearest_distance(zi, bank))
    threshold = float(np.quantile(np.concatenate(loo), quantile))
    bank = np.concatenate(z)
    step = TRACE_HZ // SAMPLE_HZ
    out = []
    for r in rollouts:
        zs = (r["state"][::step] - mean) / std
        dist, idx = nearest(zs, bank)
        t = np.arange(len(dist)) / SAMPLE_HZ
        leaves = leave_time(t, dist, threshold, hold_s)
        k = int(dist.argmax()) if leaves is None else round(leaves * SAMPLE_HZ)
        off = zs[k] - bank[idx[k]]
        top = [(int(j), float(off[j])) for j in np.argsort(-np.abs(off))[:3]]
        out.append(RolloutDrift(r["seed"], r["success"], r["reason"], t, dist, leaves, top,
                                r.get("base_pose")))
    return DriftReport(threshold, [np.arange(len(d)) / SAMPLE_HZ for d in loo], loo,
                       list(demo_poses), out)


def state_names() -> list[str]:
    """Names of the 46 proprio dims (GR00T's UNITREE_G1_SONIC order)."""
    from univlat.sim.robot import JOINT_NAMES

    return ([j.removesuffix("_joint") for j in JOINT_NAMES] + [f"hand_{i}" for i in range(14)]
            + ["gravity_x", "gravity_y", "gravity_z"])


def format_drift(rep: DriftReport, names: list[str] | None = None, width: int = 60) -> str:
    names = names or state_names()
    lines = [f"in-distribution threshold (demonstrations' leave-one-out distance, 95th "
             f"percentile): {rep.threshold:.2f}",
             "| rollout | outcome | leaves at (s) | ends (s) | median distance | max | "
             "off the data in (z) |", "|---|---|---:|---:|---:|---:|---|"]
    for r in rep.rollouts:
        outcome = "success" if r.success else f"failed ({r.reason})"
        if len(outcome) > width:
            outcome = outcome[:width - 3] + "..."
        leaves = "-" if r.leaves_at is None else f"{r.leaves_at:.1f}"
        off = ", ".join(f"{names[j] if j < len(names) else j} {v:+.0f}" for j, v in r.off_dims)
        lines.append(f"| {r.seed} | {outcome} | {leaves} | {r.time[-1]:.1f} | "
                     f"{np.median(r.distance):.2f} | {r.distance.max():.2f} | {off} |")
    return "\n".join(lines)


def plot_drift(rep: DriftReport, path: str | Path, title: str = "") -> Path:
    """Left: distance to the demonstrations over time (demonstrations' own spread in grey,
    each rollout in colour: green succeeded, red failed, a dot where it leaves). Right: the
    true base paths seen from above."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, top) = plt.subplots(1, 2, figsize=(12, 4.5), width_ratios=(1.6, 1))
    for t, d in zip(rep.demo_time, rep.demo_distance, strict=True):
        ax.plot(t, d, color="0.7", lw=0.8)
    for r in rep.rollouts:
        color = "tab:green" if r.success else "tab:red"
        ax.plot(r.time, r.distance, color=color, lw=1.2, alpha=0.85)
        if r.leaves_at is not None:
            i = round(r.leaves_at * SAMPLE_HZ)
            ax.plot(r.leaves_at, r.distance[min(i, len(r.distance) - 1)], "o", color=color)
    ax.axhline(rep.threshold, color="k", ls="--", lw=1, label="demos' 95th percentile")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("distance to nearest demonstration frame (z-scored proprio)")
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(title or "state drift")
    for p in rep.demo_poses:
        top.plot(p[:, 1], p[:, 0], color="0.7", lw=0.8)
    for r in rep.rollouts:
        if r.base_pose is not None:
            color = "tab:green" if r.success else "tab:red"
            top.plot(r.base_pose[:, 1], r.base_pose[:, 0], color=color, lw=1.2)
            top.plot(r.base_pose[-1, 1], r.base_pose[-1, 0], "x", color=color)
    top.invert_xaxis()  # +y (the robot's left) drawn on the left
    top.set_xlabel("y (m)")
    top.set_ylabel("x (m, forward)")
    top.set_title("true base path (grey: demonstrations)")
    top.set_aspect("equal", adjustable="datalim")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
