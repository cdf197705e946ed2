"""Where in a task does a trained policy fail? The expert acts until it enters a phase (or
until a time), then the policy takes over from the expert's own state (issue 14, step 1).

A policy that fails from the start may fail because of one early phase, after which nothing
it does is in the demonstrations; handing over later isolates the phase it cannot do. The
policy's controller runs from the first step (its skin calibration, 4-frame history and chunk
schedule are those of a normal rollout); until the handover its tokens are discarded and the
expert's are executed.

    python benchmarks/handover_probe.py CHECKPOINT --task sweeping --until sweep \
        --seeds 100000 100001 [--trace SEED] [--codec-crf 30]

`--until none` is the plain closed loop; `--at-time S` hands over at S seconds whatever the
phase (an early handover: does the policy fail only to get going?). `--trace SEED` prints,
every 0.5 s after the handover, the base pose and the robot-table force of one more rollout.
`--codec-crf` passes every live camera frame through the recording's video codec at that CRF
(as the training frames were).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path
from typing import Any

import numpy as np


def codec_roundtrip(image: np.ndarray, crf: int) -> np.ndarray:
    """One frame through the recording's encoder and decoder (as an intra frame)."""
    from univlat.data.video import decode_video, encode_video

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "frame.mp4"
        encode_video(path, np.repeat(image[None], 2, axis=0), fps=50, crf=crf)
        return decode_video(path)[0]


class Handover:
    """The expert until its `phase` first equals `until` (or until `at_time` seconds), the
    policy from then on."""

    def __init__(self, policy: Any, until: str, codec_crf: int | None = None,
                 at_time: float | None = None) -> None:
        self.policy, self.until, self.codec_crf = policy, until, codec_crf
        self.at_time = at_time
        self.trace_every: int | None = None

    def reset(self, env: Any, seed: int) -> None:
        self.policy.reset(env, seed)
        self.handed_at: float | None = None
        self._frames: dict[str, tuple[bytes, np.ndarray]] = {}

    def _recorded_look(self, obs: dict[str, Any]) -> dict[str, Any]:
        obs = dict(obs)
        for key in [k for k in obs if k.startswith("observation.images.")]:
            raw = obs[key].tobytes()
            if self._frames.get(key, (None,))[0] != raw:  # a new 10 Hz frame
                self._frames[key] = (raw, codec_roundtrip(obs[key], self.codec_crf))
            obs[key] = self._frames[key][1]
        return obs

    def __call__(self, env: Any, obs: dict[str, Any]) -> np.ndarray:
        if self.codec_crf is not None:
            obs = self._recorded_look(obs)
        token = self.policy(env, obs)
        if (self.until != "none" or self.at_time is not None) and self.handed_at is None:
            expert = env.task.expert(env)  # advances the expert's phase machine
            if self.at_time is not None:
                if env.time < self.at_time - 1e-9:
                    return expert
            elif getattr(env.task, "phase", None) != self.until:
                return expert
            self.handed_at = round(env.time, 2)
        if self.trace_every and round(env.time * 50) % self.trace_every == 0:
            x, y, yaw = env.base_pose()
            force = env.task.table_force[-1] if getattr(env.task, "table_force", None) else 0.0
            print(f"  t = {env.time:5.2f} s  base x {x:+.3f} y {y:+.3f} yaw {yaw:+.3f}  "
                  f"robot-table force {force:5.1f} N", flush=True)
        return token


def turned_after(rec: Any, handed_at: float | None) -> float | None:
    """Degrees the base turned (unwrapped, left positive) from the handover to the end."""
    if handed_at is None or not len(rec.base_poses):
        return None
    from univlat.sim.env import CONTROL_HZ  # the poses are one per control step

    yaw = np.unwrap(np.asarray(rec.base_poses, float)[:, 2])
    i = min(round(handed_at * CONTROL_HZ), len(yaw) - 1)
    return round(float(np.degrees(yaw[-1] - yaw[i])), 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--task", default="sweeping")
    ap.add_argument("--until", default="sweep",
                    help="the expert's phase at which the policy takes over; none: from the start")
    ap.add_argument("--at-time", type=float, default=None,
                    help="hand over at this time (s) instead of at a phase")
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(100_000, 100_005)))
    ap.add_argument("--execute", type=int, default=None, help="tokens per chunk (the task's)")
    ap.add_argument("--trace", type=int, default=None, help="one more rollout, traced")
    ap.add_argument("--codec-crf", type=int, default=None)
    args = ap.parse_args()

    import torch

    from univlat.model.inference import ChunkPredictor
    from univlat.sim.env import G1SkinEnv, SimSettings
    from univlat.sim.policy_control import PolicyController
    from univlat.sim.rollout import run_episode
    from univlat.sim.tasks import make_task

    torch.set_num_threads(1)
    task = make_task(args.task)
    policy = PolicyController(ChunkPredictor.from_checkpoint(args.checkpoint),
                              execute=args.execute or task.execute_tokens)
    ctrl = Handover(policy, args.until, args.codec_crf, args.at_time)
    env = G1SkinEnv(task, SimSettings())
    wins = 0
    for seed in args.seeds:
        rec = run_episode(env, ctrl, seed)
        result = rec.result
        wins += result.success
        print(json.dumps({"seed": seed, "until": args.until, "handed_at": ctrl.handed_at,
                          "success": result.success, "reason": result.reason,
                          "stages": result.stages, "metrics": result.metrics,
                          "turned_after_handover_deg": turned_after(rec, ctrl.handed_at)}),
              flush=True)
    where = f"{args.at_time} s" if args.at_time is not None else f"the expert's {args.until!r}"
    print(f"{wins}/{len(args.seeds)} successful, handed over at {where}")
    if args.trace is not None:
        ctrl.trace_every = 25
        print(f"traced rollout, seed {args.trace}:")
        print(run_episode(env, ctrl, args.trace).result.reason)


if __name__ == "__main__":
    main()
