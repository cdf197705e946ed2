"""Does a policy diverge in closed loop because its observations differ from the recorded
ones, or because of its own feedback? (issue 14, step 1)

Replays a demonstration's recorded tokens in the live simulator (same seed, so the same scene)
for `--steps` control steps, compares each live observation modality with the recorded one,
then plays the policy on recorded, live and mixed observations along that same path and prints
one decoded command (`--command`, default 9: the left elbow offset, rad). If every mix gives
the policy's recorded-observation commands, the observations are not why it leaves the
demonstrations in closed loop; its own actions feeding back are.

    python benchmarks/live_vs_recorded_probe.py CHECKPOINT DATASET [--episode 1] [--steps 12]
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from open_loop_fit import ReplayEnv, replay_arguments

TACTILE = "observation.tactile."


def recorded_task(task, seed: int, params: dict):
    """The task as the recording drew this episode: its demonstration task (recordings since
    `Task.demonstration_task`) or the task itself (older ones), whichever draws the recorded
    scene from the seed."""
    for candidate in (task.demonstration_task(), task):
        if candidate.sample(np.random.default_rng(seed)) == params:
            return candidate
    raise ValueError(f"episode seed {seed}: no variant of task {task.name!r} draws the "
                     f"recorded scene {params}")


def main() -> None:
    ap = replay_arguments(__doc__.split("\n")[0])
    ap.add_argument("--episode", type=int, default=1)
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--command", type=int, default=9, help="command index (decoder layout)")
    args = ap.parse_args()

    import torch

    from univlat.data.lerobot import LeRobotDataset
    from univlat.model.inference import ChunkPredictor
    from univlat.sim.decoder import ARM_SCALE, token_to_command
    from univlat.sim.env import G1SkinEnv, SimSettings
    from univlat.sim.gym_env import G1TaskEnv
    from univlat.sim.policy_control import PolicyController
    from univlat.sim.tasks import make_task

    torch.set_num_threads(2)
    recording = json.loads((Path(args.dataset) / "meta" / "sim_recording.json").read_text())
    ds = LeRobotDataset(args.dataset)
    arrays = ds.load_episode(args.episode, [*ds.features, "action.motion_token"])
    tokens = arrays["action.motion_token"]
    seed = recording["episodes"][args.episode]["seed"]
    task = recorded_task(make_task(recording["task"]), seed,
                         recording["episodes"][args.episode]["params"])
    live_env = G1TaskEnv(sim=G1SkinEnv(task, SimSettings()))
    live_env.reset(seed=seed)
    live = [live_env.recording_observation]
    for k in range(args.steps - 1):
        live_env.step(tokens[k])
        live.append(live_env.recording_observation)
    keys = [k for k in arrays if k.startswith("observation.")]
    print(f"episode {args.episode} (seed {seed}), {args.steps} steps of the recorded tokens")
    for key in keys:
        diff = np.abs(np.stack([np.asarray(o[key], float) for o in live])
                      - arrays[key][: args.steps].astype(float))
        print(f"  {key:38s} live - recorded: max {diff.max():7.3f}, mean {diff.mean():.4f}")

    predictor = ChunkPredictor.from_checkpoint(args.checkpoint)
    skin = {k[len(TACTILE):]: v for k, v in arrays.items() if k.startswith(TACTILE)}

    def play(use_live) -> list[float]:
        env = ReplayEnv(ds.episodes[args.episode].tasks[0], skin)
        ctrl = PolicyController(predictor, execute=args.execute)
        ctrl.reset(env, seed=args.episode)
        out = []
        for k in range(args.steps):
            obs = {key: (live[k][key] if use_live(key) else arrays[key][k]) for key in keys}
            out.append(float(token_to_command(ctrl(env, obs))[args.command]))
        return out

    scale = ARM_SCALE if args.command >= 6 else 1.0
    rows = {"expert (recorded token)": [float(token_to_command(t)[args.command])
                                        for t in tokens[: args.steps]],
            "policy, recorded obs": play(lambda key: False),
            "policy, live obs": play(lambda key: True),
            "policy, live images only": play(lambda key: "images" in key),
            "policy, live state only": play(lambda key: key == "observation.state"),
            "policy, live skin only": play(lambda key: key.startswith(TACTILE))}
    print(f"command {args.command} (x {scale}) per step:")
    for name, values in rows.items():
        print(f"  {name:26s}", " ".join(f"{v * scale:5.2f}" for v in values))


if __name__ == "__main__":
    main()
