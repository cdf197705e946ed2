"""What the end of a hug looks like to a policy without memory (issue 14, step 1).

Two measurements, each against the start of an episode (arms at nominal, nothing touching, the
person 0.7-1.1 m ahead of the pelvis, whose label is "walk up and raise the arms"):

- `expert`: the expert on the evaluation seeds; how far ahead the person stands at the first
  step of its `stand` phase (arms back at nominal), and the outcome.
- `arms CHECKPOINT --seed S`: a trained policy's commanded arm pose from 0.5 s before the person
  leaves, every 0.2 s: shoulder pitch, roll, yaw and elbow (rad from nominal), its distance to
  the approach's open ring and to the expert's let-go pose, and the person's distance.

    python benchmarks/hugging_leave_probe.py expert [--seeds 100000 ... ]
    python benchmarks/hugging_leave_probe.py arms CHECKPOINT --seed 100004
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np


def _run(controller: Any, seed: int) -> tuple[Any, Any]:
    from univlat.sim.env import G1SkinEnv, SimSettings
    from univlat.sim.rollout import run_episode
    from univlat.sim.tasks import make_task

    env = G1SkinEnv(make_task("hugging"), SimSettings())
    return run_episode(env, controller, seed).result, env.task


def expert_leave(seeds: list[int]) -> None:
    from univlat.sim.rollout import ExpertController

    class StandWatch(ExpertController):
        """The expert; notes the person's distance once its arms are back at nominal."""

        ahead: float | None = None

        def __call__(self, env: Any, obs: dict[str, Any]) -> np.ndarray:
            token = super().__call__(env, obs)
            if env.task.phase == "stand" and self.ahead is None:
                self.ahead = float(env.task.person_in_robot_frame(env)[0])
            return token

    print("seed    start (m)  ahead at arms-down (m)  peak (N)  outcome")
    for seed in seeds:
        ctrl = StandWatch()
        result, task = _run(ctrl, seed)
        ahead = "-" if ctrl.ahead is None else f"{ctrl.ahead:.2f}"
        print(f"{seed}  {task.params['distance']:9.2f}  {ahead:>22}  "
              f"{max(task.log['total']):8.0f}  {result.reason}")


def policy_arms(checkpoint: str, seed: int) -> None:
    import torch

    from univlat.model.inference import ChunkPredictor
    from univlat.sim.decoder import ARM_SCALE, token_to_command
    from univlat.sim.policy_control import PolicyController
    from univlat.sim.tasks.hugging import _LET_GO, _OPEN, HumanRobotHugging

    torch.set_num_threads(1)
    policy = PolicyController(ChunkPredictor.from_checkpoint(checkpoint),
                              execute=HumanRobotHugging.execute_tokens)
    rows: list[tuple[float, np.ndarray, float, float | None]] = []

    class Arms:
        def reset(self, env: Any, seed: int) -> None:
            if hasattr(policy, "reset"):
                policy.reset(env, seed)

        def __call__(self, env: Any, obs: dict[str, Any]) -> np.ndarray:
            token = policy(env, obs)
            arm = token_to_command(token)[6:13] * ARM_SCALE  # left arm, rad from nominal
            rows.append((env.time, arm, float(env.task.person_in_robot_frame(env)[0]),
                         env.task.disengage_t))
            return token

    result, _ = _run(Arms(), seed)
    print(f"seed {seed}: {result.reason}")
    print("    t  pitch   roll    yaw  elbow  to ring  to let-go  ahead (m)")
    for t, q, ahead, leave in rows[::10]:
        if leave is None or t < leave - 0.5:
            continue
        ring = np.linalg.norm(q[:4] - _OPEN[:4])
        let_go = np.linalg.norm(q[:4] - _LET_GO[:4])
        print(f"{t:5.2f} {q[0]:6.2f} {q[1]:6.2f} {q[2]:6.2f} {q[3]:6.2f} {ring:8.2f} "
              f"{let_go:10.2f} {ahead:10.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="what", required=True)
    ex = sub.add_parser("expert", help="the person's distance once the expert's arms are down")
    ex.add_argument("--seeds", type=int, nargs="+", default=list(range(100_000, 100_010)))
    arms = sub.add_parser("arms", help="a policy's arm pose after the person leaves")
    arms.add_argument("checkpoint")
    arms.add_argument("--seed", type=int, default=100_000)
    args = ap.parse_args()
    if args.what == "expert":
        expert_leave(args.seeds)
    else:
        policy_arms(args.checkpoint, args.seed)


if __name__ == "__main__":
    main()
