"""How much a policy must get right to close a hug, and to hold one (issue 14, step 1).

Two measurements of the expert, each against the policy's command error (about 0.017 rad RMS
on the arms at the medium scale, `open_loop_fit.py`):

- `lead DATASET`: in a recording's close phase (the left elbow command rising, between the ring
  and the hug), how far the recorded command runs ahead of the measured elbow, and how fast it
  rises. A lead the size of the policy's error is a motion a replanning policy cannot tell
  from standing still.
- `hold`: 1 s into the expert's hold its command is frozen (no integral loop to compensate)
  and a constant offset added to both arms' closing direction (elbow flexion and shoulder
  adduction, the hug's path); the forearm forces over the next 1-2 s. A force that barely
  moves says the hold tolerates the policy's error.

    python benchmarks/hugging_close_probe.py lead runs/hug-v7/data/hugging [--episodes 5]
    python benchmarks/hugging_close_probe.py hold [--seeds 100000 100001]
"""

from __future__ import annotations

import argparse

import numpy as np

_ELBOW_L, _ROLL_L, _ELBOW_R, _ROLL_R = 6 + 3, 6 + 1, 13 + 3, 13 + 1  # command indices


def close_lead(dataset: str, episodes: int) -> None:
    from univlat.data.lerobot import LeRobotDataset
    from univlat.sim.decoder import ARM_SCALE, token_to_command
    from univlat.sim.robot import JOINT_NAMES, nominal_pose

    ds = LeRobotDataset(dataset)
    joint = JOINT_NAMES.index("left_elbow_joint")
    nominal = nominal_pose()[joint]
    print("episode  close frames  command rate (rad/s)  lead median  lead p90 (rad)")
    for e in range(min(episodes, len(ds.episodes))):
        arrays = ds.load_episode(e, ["observation.state", "action.motion_token", "timestamp"])
        command = np.array([token_to_command(t)[_ELBOW_L] for t in arrays["action.motion_token"]])
        command *= ARM_SCALE  # rad from nominal
        measured = arrays["observation.state"][:, joint] - nominal
        rate = np.gradient(command, np.asarray(arrays["timestamp"], float).ravel())
        # rising past the ring's 0.30 rad, short of any hug's 1.0-1.2
        closing = (rate > 0.03) & (command > 0.35) & (command < 1.0)
        lead = (command - measured)[closing]
        print(f"{e:7d}  {int(closing.sum()):12d}  {np.median(rate[closing]):20.3f}  "
              f"{np.median(lead):11.4f}  {np.percentile(lead, 90):14.4f}")


def hold_offset(seeds: list[int], offsets: list[float]) -> None:
    from univlat.sim.decoder import ARM_SCALE, command_to_token, token_to_command
    from univlat.sim.env import G1SkinEnv
    from univlat.sim.tasks.hugging import HumanRobotHugging

    print("seed    offset (rad)  forearm L  forearm R (N, mean over 1-2 s of the offset)")
    for seed in seeds:
        for offset in offsets:
            task = HumanRobotHugging(participants=(0,))
            env = G1SkinEnv(task)
            env.reset(seed)
            held_since, forces, frozen = None, [], None
            while env.time < 15.0 and task.phase in ("approach", "close", "hold"):
                token = frozen if frozen is not None else np.asarray(task.expert(env),
                                                                     np.float32)
                if task.phase == "hold" and held_since is None:
                    held_since = env.time
                if held_since is not None and env.time > held_since + 1.0:
                    frozen = token  # the expert's last decision, held
                    u = token_to_command(token)
                    step = offset / ARM_SCALE
                    u[_ELBOW_L] += step
                    u[_ELBOW_R] += step
                    u[_ROLL_L] -= step  # adduction: the left roll closes downwards
                    u[_ROLL_R] += step  # the right one mirrored
                    token = command_to_token(u)
                    if env.time > held_since + 2.0:
                        forces.append((task.log["fl"][-1], task.log["fr"][-1]))
                    if env.time > held_since + 3.0:
                        break
                env.step(token)
            f = np.array(forces) if forces else np.full((1, 2), np.nan)
            print(f"{seed}  {offset:+12.3f}  {f[:, 0].mean():9.1f}  {f[:, 1].mean():9.1f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="what", required=True)
    lead = sub.add_parser("lead", help="the close's command lead in a recording")
    lead.add_argument("dataset")
    lead.add_argument("--episodes", type=int, default=5)
    hold = sub.add_parser("hold", help="the hold's forearm force against a command offset")
    hold.add_argument("--seeds", type=int, nargs="+", default=[100000, 100001])
    hold.add_argument("--offsets", type=float, nargs="+",
                      default=[0.0, 0.01, 0.02, 0.05, -0.01, -0.02, -0.05])
    args = ap.parse_args()
    if args.what == "lead":
        close_lead(args.dataset, args.episodes)
    else:
        hold_offset(args.seeds, args.offsets)


if __name__ == "__main__":
    main()
