"""How well a trained checkpoint reproduces its own demonstrations, open loop (issue 14, step 1).

The policy is driven exactly as in closed loop (`PolicyController`: skin calibration, 4-frame
history, a chunk every `execute` steps played open loop), but every observation is the
recorded one, so its errors cannot compound. Compared in the decoder's 20-dim command space
(what the robot executes), per command group:

- error: RMS of (policy - expert) command, against the expert's own std over the episode
  (an error near the std means the policy has not learnt the group at all);
- jitter: mean |u[t+1] - u[t]| of the policy's commands against the expert's (a policy whose
  sampled chunks are noisy moves every joint even where the expert holds it still).

And whether the flow-matching head denoises at all: the slope of its velocity along a small
perturbation of the noisy actions, d<v, dx>/|dx|^2, at flow times t (x_t = (1 - t) noise +
t action, v -> action - noise). A head that has learnt the flow has slope -1/(1 - t); one that
has learnt only the conditional mean of the action has slope 0 and keeps all its initial
noise in every chunk it samples; the spread of 16 chunks sampled for one observation
(normalised units; 1.0 = the noise kept whole) says the same from the outputs.

    python benchmarks/open_loop_fit.py CHECKPOINT DATASET [--episodes 2] [--execute N]
"""

from __future__ import annotations

import argparse
from types import SimpleNamespace

import numpy as np

GROUPS = {"base velocity": slice(0, 3), "waist": slice(3, 6), "left arm": slice(6, 13),
          "right arm": slice(13, 20)}


class ReplayEnv:
    """The policy controller's view of an environment: the instruction, and as the standby the
    skin is calibrated on, the episode's first recorded frames (the baseline training used)."""

    def __init__(self, instruction: str, skin: dict[str, np.ndarray]) -> None:
        self.task = SimpleNamespace(instruction=instruction)
        self.skin = skin  # device -> (T, C) recorded raw counts

    def standby_skin_frames(self, n: int) -> list[dict[str, np.ndarray]]:
        return [{d: frames[k] for d, frames in self.skin.items()} for k in range(n)]


def replay(checkpoint: str, data: str, episode: int, execute: int,
           inference_steps: int | None = None) -> tuple[np.ndarray, ...]:
    import torch

    from univlat.data.lerobot import LeRobotDataset
    from univlat.model.inference import ChunkPredictor
    from univlat.sim.decoder import token_to_command
    from univlat.sim.policy_control import PolicyController

    torch.set_num_threads(2)
    ds = LeRobotDataset(data)
    arrays = ds.load_episode(episode, [*ds.features, "action.motion_token"])  # either schema
    instruction = ds.episodes[episode].tasks[0]
    predictor = ChunkPredictor.from_checkpoint(checkpoint)
    if inference_steps:  # a diagnosis knob: is the error the sampler's resolution?
        predictor.policy.cfg.head.num_inference_steps = inference_steps
    ctrl = PolicyController(predictor, execute=execute)
    prefix = "observation.tactile."
    env = ReplayEnv(instruction, {k[len(prefix):]: v for k, v in arrays.items()
                                  if k.startswith(prefix)})
    ctrl.reset(env, seed=episode)
    n = len(arrays["observation.state"])
    policy, expert = [], []
    for k in range(n):
        obs = {key: arrays[key][k] for key in arrays if key.startswith("observation.")}
        policy.append(token_to_command(ctrl(env, obs)))
        expert.append(token_to_command(arrays["action.motion_token"][k]))
    return np.asarray(policy), np.asarray(expert)


def denoising(checkpoint: str, data: str, frame: int = 300) -> tuple[list, float]:
    """[(t, slope)] of the head's velocity along a perturbation of x_t, and the spread of 16
    sampled chunks for one recorded observation."""
    import torch

    from univlat.data.lerobot import LeRobotDataset
    from univlat.model.inference import ChunkPredictor
    from univlat.sim.env import VIEW_NAMES

    ds = LeRobotDataset(data)
    arrays = ds.load_episode(0)
    frame = min(frame, len(arrays["observation.state"]) - 1)
    pred = ChunkPredictor.from_checkpoint(checkpoint)
    pol = pred.policy
    obs = {"instruction": ds.episodes[0].tasks[0], "state": arrays["observation.state"][frame],
           "images": np.stack([arrays[f"observation.images.{v}"][frame] for v in VIEW_NAMES])}
    if pol.tactile is not None:  # an untouched history: zeros after the deadband
        obs["tactile"] = np.zeros((pol.cfg.tactile.history, pol.cfg.tactile.feature_dim),
                                  np.float32)
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        pre = pol._prefix(pred.batch_from_observations([obs]), pol.device)
        shape = (1, pol.cfg.head.action_horizon, pol.cfg.head.max_action_dim)
        x = torch.randn(shape, generator=gen)
        dx = 0.1 * torch.randn(shape, generator=gen)
        slopes = []
        for t in (0.1, 0.5, 0.9):
            bucket = pol.action_head.time_bucket(torch.tensor([t]))

            def v(x_, b=bucket):
                return pol.action_head.run_trunk(x_, b, pre["prefix"], pre["vl"],
                                                 pre["vlo"].mask, pre["vlo"].image_mask,
                                                 pre["emb"])[0]

            slopes.append((t, float(((v(x + dx) - v(x)) * dx).sum() / (dx * dx).sum())))
        chunks = pol.predict_chunk(pred.batch_from_observations([obs] * 16), generator=gen)
    return slopes, float(chunks.std(0).mean())


def replay_arguments(description: str) -> argparse.ArgumentParser:
    """The arguments of a script that replays recorded episodes through a checkpoint."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("checkpoint")
    ap.add_argument("dataset")
    ap.add_argument("--episodes", type=int, default=2, help="episodes 0..N-1 (default 2)")
    ap.add_argument("--execute", type=int, default=16, help="tokens played per chunk")
    return ap


def main() -> None:
    ap = replay_arguments(__doc__.split("\n")[0])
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
    slopes, spread = denoising(args.checkpoint, args.dataset)
    print("denoising slope d<v,dx>/|dx|^2 (ideal -1/(1-t)): " + ", ".join(
        f"t={t}: {k:+.2f} (ideal {-1 / (1 - t):+.2f})" for t, k in slopes))
    print(f"spread of 16 chunks sampled for one observation: {spread:.2f} (1.0: noise kept)")


if __name__ == "__main__":
    main()
