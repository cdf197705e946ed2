"""How well a trained checkpoint reproduces its own demonstrations, open loop (issue 14, step 1).

The policy is driven exactly as in closed loop (`PolicyController`: skin calibration, 4-frame
history, a chunk every `execute` steps played open loop), but every observation is the
recorded one, so its errors cannot compound. Compared in the decoder's 20-dim command space
(what the robot executes), per command group:

- error: RMS of (policy - expert) command, against the expert's own std over the episode
  (an error near the std means the policy has not learnt the group at all);
- jitter: mean |u[t+1] - u[t]| of the policy's commands against the expert's (a policy whose
  sampled chunks are noisy moves every joint even where the expert holds it still).

    python benchmarks/open_loop_fit.py CHECKPOINT DATASET [--episodes 2] [--execute N]
"""

from __future__ import annotations

import argparse
from types import SimpleNamespace

import numpy as np

GROUPS = {"base velocity": slice(0, 3), "waist": slice(3, 6), "left arm": slice(6, 13),
          "right arm": slice(13, 20)}


class ReplayEnv:
    """The policy controller's view of an environment: the instruction and the step."""

    def __init__(self, instruction: str) -> None:
        self.task = SimpleNamespace(instruction=instruction)


def replay(checkpoint: str, data: str, episode: int, execute: int,
           inference_steps: int | None = None) -> tuple[np.ndarray, ...]:
    import torch

    from univlat.data.lerobot import LeRobotDataset
    from univlat.model.inference import ChunkPredictor
    from univlat.sim.decoder import token_to_command
    from univlat.sim.policy_control import PolicyController

    torch.set_num_threads(2)
    ds = LeRobotDataset(data)
    arrays = ds.load_episode(episode)
    instruction = ds.episodes[episode].tasks[0]
    predictor = ChunkPredictor.from_checkpoint(checkpoint)
    if inference_steps:  # a diagnosis knob: is the error the sampler's resolution?
        predictor.policy.cfg.head.num_inference_steps = inference_steps
    ctrl = PolicyController(predictor, execute=execute)
    env = ReplayEnv(instruction)
    ctrl.reset(env, seed=episode)
    n = len(arrays["observation.state"])
    policy, expert = [], []
    for k in range(n):
        obs = {key: arrays[key][k] for key in arrays if key.startswith("observation.")}
        policy.append(token_to_command(ctrl(env, obs)))
        expert.append(token_to_command(arrays["action.motion_token"][k]))
    skip = ctrl.calibration_steps  # the controller stands while it calibrates the skin
    return np.asarray(policy)[skip:], np.asarray(expert)[skip:]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("checkpoint")
    ap.add_argument("dataset")
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--execute", type=int, default=16)
    ap.add_argument("--inference-steps", type=int, default=None,
                    help="flow-matching steps (default: the checkpoint's)")
    args = ap.parse_args()
    pol, exp = zip(*(replay(args.checkpoint, args.dataset, e, args.execute,
                            args.inference_steps)
                     for e in range(args.episodes)), strict=True)
    p, x = np.concatenate(pol), np.concatenate(exp)
    print(f"{args.checkpoint} on {args.dataset}, episodes 0-{args.episodes - 1}, "
          f"{len(p)} steps, execute {args.execute}, inference steps "
          f"{args.inference_steps or 'as trained'}")
    print("| command group | RMS error | expert std | policy jitter | expert jitter |")
    print("|---|---:|---:|---:|---:|")
    for name, sl in GROUPS.items():
        err = np.sqrt(np.mean((p[:, sl] - x[:, sl]) ** 2))
        std = float(np.sqrt(np.mean(x[:, sl].var(0))))
        jit_p = float(np.abs(np.diff(p[:, sl], axis=0)).mean())
        jit_x = float(np.abs(np.diff(x[:, sl], axis=0)).mean())
        print(f"| {name} | {err:.3f} | {std:.3f} | {jit_p:.4f} | {jit_x:.4f} |")


if __name__ == "__main__":
    main()
