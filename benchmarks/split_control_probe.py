"""Which half of a task does a trained policy fail, the walk or the arms? (issue 14, step 1)

The policy drives one part of the 20-dim command (`--policy-drives base`: the base velocity;
`upper`: waist and both arms) and the privileged expert the rest, every step, in closed loop.
A rollout that succeeds, or fails later, when the expert drives the other part puts the
failure in that part: for Hugging, whether the policy cannot slow its walk-up or cannot hold
its arms in the open ring while it walks.

    python benchmarks/split_control_probe.py CHECKPOINT --task hugging --policy-drives base \
        [--seeds 100000 100001 ...]
"""

from __future__ import annotations

import argparse
import json
from typing import Any

import numpy as np

#: command slices (the decoder's layout): base velocity, then waist and the two arms
PARTS = {"base": slice(0, 3), "upper": slice(3, 20)}


class SplitControl:
    """The policy's command for `part`, the expert's for everything else."""

    def __init__(self, policy: Any, part: str) -> None:
        self.policy, self.part = policy, PARTS[part]

    def reset(self, env: Any, seed: int) -> None:
        self.policy.reset(env, seed)

    def __call__(self, env: Any, obs: dict[str, Any]) -> np.ndarray:
        from univlat.sim.decoder import command_to_token, token_to_command

        mine = token_to_command(self.policy(env, obs))
        command = token_to_command(env.task.expert(env))  # the expert keeps its own state
        command[self.part] = mine[self.part]
        return command_to_token(command)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--task", default="hugging")
    ap.add_argument("--policy-drives", choices=sorted(PARTS), default="base")
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(100_000, 100_005)))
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
                              execute=task.execute_tokens)
    env = G1SkinEnv(task, SimSettings())
    ctrl = SplitControl(policy, args.policy_drives)
    wins = 0
    for seed in args.seeds:
        rec = run_episode(env, ctrl, seed)
        wins += rec.result.success
        print(json.dumps({"seed": seed, "policy_drives": args.policy_drives,
                          "success": rec.result.success, "reason": rec.result.reason,
                          "ended_s": rec.steps / 50, "metrics": rec.result.metrics}), flush=True)
    print(f"{wins}/{len(args.seeds)} successful, the policy driving {args.policy_drives!r}")


if __name__ == "__main__":
    main()
