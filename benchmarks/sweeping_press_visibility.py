"""How much of Table Sweeping's press can the skin see?

The expert holds its left arm's press on the table and the cards at 6 N from the true contact
force. A policy can learn that loop from touch only where the left sleeve feels the press. The
sleeve's taxels cover the upper arm and the forearm (`left_elbow_link`). The sweeping cuff
rides on the wrist links and carries no skin. This script runs the expert and, on every
control step where the arm presses the table or a card, notes which of those bodies bears the
force. It then prints how often the sleeve reads at least `--counts` above its first frame on
some taxel in those steps.

    python benchmarks/sweeping_press_visibility.py --seeds 0 1 2 3 4
"""

from __future__ import annotations

import argparse

import numpy as np

BODIES = ("left_elbow_link", "left_wrist_pitch_link", "left_wrist_yaw_link")
PRESSED_N = 1.0  # N on a body: that body is pressing


def press_by_body(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(T, len(BODIES)) normal force each body bears on the table and the cards, and (T,) the
    sleeve's largest reading above its first frame, per control step of one expert episode."""
    import mujoco

    from univlat.sim.env import G1SkinEnv
    from univlat.sim.tasks import make_task

    task = make_task("sweeping")
    env = G1SkinEnv(task)
    obs = env.reset(seed)
    m = env.model
    column = {m.body(name).id: j for j, name in enumerate(BODIES)}
    base = obs["observation.tactile.left_arm"].astype(np.float32)
    f6 = np.zeros(6)
    forces, sleeve = [], []
    for _ in range(env.max_steps):
        obs = env.step(task.expert(env))
        d = env.data
        row = np.zeros(len(BODIES))
        for i in range(d.ncon):
            c = d.contact[i]
            b1, b2 = int(m.geom_bodyid[c.geom1]), int(m.geom_bodyid[c.geom2])
            for arm, other in ((b1, b2), (b2, b1)):
                if arm in column and (other == task.table or other in task.cards):
                    mujoco.mj_contactForce(m, d, i, f6)
                    row[column[arm]] += abs(f6[0])
        forces.append(row)
        sleeve.append(float((obs["observation.tactile.left_arm"] - base).max()))
        if task.done(env):  # every object across and still
            break
    return np.asarray(forces), np.asarray(sleeve)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    p.add_argument("--counts", type=float, default=8.0,
                   help="counts above the first frame that mark a felt press (default 8: 8x the "
                   "skin's noise std, 0.2 N)")
    args = p.parse_args()
    parts = [press_by_body(s) for s in args.seeds]
    forces = np.concatenate([f for f, _ in parts])
    felt = np.concatenate([s for _, s in parts]) >= args.counts
    pressed = forces.max(1) > PRESSED_N
    forearm = forces[:, 0] > PRESSED_N
    print(f"seeds {args.seeds}: {len(forces)} control steps, pressed in {pressed.sum()} "
          f"({pressed.sum() / 50:.1f} s)")
    for j, name in enumerate(BODIES):
        on = forces[:, j] > PRESSED_N
        if on.any():
            print(f"  {name:22s} presses in {on.sum():5d} steps (median "
                  f"{np.median(forces[on, j]):4.1f} N), sleeve felt it in {felt[on].mean():.0%}")
    cuff_only = pressed & ~forearm
    print(f"  pressed through the forearm: {forearm.sum()} steps, felt in "
          f"{felt[forearm].mean() if forearm.any() else 0:.0%}; through the wrist cuff alone: "
          f"{cuff_only.sum()} steps ({cuff_only.sum() / max(pressed.sum(), 1):.0%} of the "
          f"pressed steps), felt in {felt[cuff_only].mean() if cuff_only.any() else 0:.0%}")


if __name__ == "__main__":
    main()
