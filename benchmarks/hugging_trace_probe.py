"""What a Hugging rollout does, step by step: forces, the commanded walk and arms (issue 14).

Prints every `--every` control steps from `--from` seconds: the true chest, forearm and total
robot-person forces, whether an arm link touches, the commanded forward speed, the commanded
elbow and shoulder-roll offsets (the open ring is elbow 0.30, roll 0.70; the closed hug elbow
1.45, roll -0.20), how far ahead of the pelvis the person's torso axis stands (m, the
episode starts at 0.7-1.1) and the expert's phase (its privileged script, run beside the policy). A
`checkpoint` of `expert` runs the expert itself; `--policy-drives base|upper` lets the expert
drive the other part (`split_control_probe.py`).

    python benchmarks/hugging_trace_probe.py CHECKPOINT --seed 100000 [--from 3.5] [--every 5]
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

_ELBOW_L, _ROLL_L, _ELBOW_R = 6 + 3, 6 + 1, 13 + 3  # command indices (decoder layout)


class CommandLog:
    """Wraps a controller; keeps the decoded command of every token it returns."""

    def __init__(self, inner: Any, run_expert: bool = False) -> None:
        self.inner, self.rows, self.run_expert = inner, [], run_expert

    def reset(self, env: Any, seed: int) -> None:
        self.rows = []
        if hasattr(self.inner, "reset"):
            self.inner.reset(env, seed)

    def __call__(self, env: Any, obs: dict[str, Any]) -> np.ndarray:
        from univlat.sim.decoder import ARM_SCALE, BASE_SCALE, token_to_command

        token = self.inner(env, obs)
        if self.run_expert:  # its decision is discarded: only its phase is shown
            env.task.expert(env)
        u = token_to_command(token)
        ahead = float(env.task.person_in_robot_frame(env)[0])
        self.rows.append((u[0] * BASE_SCALE[0], u[_ELBOW_L] * ARM_SCALE,
                          u[_ELBOW_R] * ARM_SCALE, u[_ROLL_L] * ARM_SCALE, ahead,
                          env.task.phase))
        return token


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("checkpoint", help="a trained checkpoint, or `expert`")
    ap.add_argument("--seed", type=int, default=100_000)
    ap.add_argument("--from", dest="start", type=float, default=0.0, help="first time shown, s")
    ap.add_argument("--every", type=int, default=5, help="control steps between rows")
    ap.add_argument("--policy-drives", choices=("all", "base", "upper"), default="all")
    args = ap.parse_args()

    import torch

    from univlat.sim.env import G1SkinEnv, SimSettings
    from univlat.sim.rollout import ExpertController, run_episode
    from univlat.sim.tasks import make_task

    torch.set_num_threads(1)
    task = make_task("hugging")
    if args.checkpoint == "expert":
        inner: Any = ExpertController()
    else:
        from univlat.model.inference import ChunkPredictor
        from univlat.sim.policy_control import PolicyController

        inner = PolicyController(ChunkPredictor.from_checkpoint(args.checkpoint),
                                 execute=task.execute_tokens)
        if args.policy_drives != "all":
            from split_control_probe import SplitControl

            inner = SplitControl(inner, args.policy_drives)
    ctrl = CommandLog(inner, run_expert=args.checkpoint != "expert"
                      and args.policy_drives == "all")
    rec = run_episode(G1SkinEnv(task, SimSettings()), ctrl, args.seed)
    log = task.log
    print(f"seed {args.seed}: {rec.result.reason}")
    print("    t  chest    fl    fr  total arm  vx cmd  elbow L  elbow R  roll L  ahead"
          "  expert phase")
    for i, t in enumerate(log["t"]):
        if t < args.start or i % args.every:
            continue
        vx, el, er, rl, ahead, phase = ctrl.rows[min(i, len(ctrl.rows) - 1)]
        print(f"{t:5.2f} {log['chest'][i]:6.1f} {log['fl'][i]:5.1f} {log['fr'][i]:5.1f} "
              f"{log['total'][i]:6.1f} {int(log['arms_touch'][i]):3d} {vx:7.3f} {el:8.2f} "
              f"{er:8.2f} {rl:7.2f} {ahead:6.2f}  {phase}")


if __name__ == "__main__":
    main()
