r"""How much of a task's contact can the skin feel?

Each task's expert decides on true contact forces, and a policy can learn those decisions from
touch only where the skin feels the contact. The garment covers the torso and the two sleeves
(upper arm and forearm). The hands, the wrists and any task accessory on them (Sweeping's cuff)
carry no skin. This script runs the expert. On every control step it sums, per robot body, the
normal force of that body's contacts with anything but the robot itself and the floor (or only
with the bodies `--with` names). It then prints how often the body's skin device reads at least
`--counts` above its first frame on some taxel while the body is in contact.

    python benchmarks/touch_visibility.py --task sweeping --with table obj_ic_card \
        obj_cardboard_card
    python benchmarks/touch_visibility.py --task basket --seeds 0 1 2
"""

from __future__ import annotations

import argparse
from collections import defaultdict

import numpy as np

CONTACT_N = 1.0  # N on a body in one step: that body is in contact


def contact_by_body(task_name: str, seed: int, others: tuple[str, ...] = ()
                    ) -> tuple[dict[str, np.ndarray], dict[str, str], dict[str, np.ndarray]]:
    """Per robot body, (T,) normal force of its contacts; the skin device each sensed body
    carries; per device, (T,) whether it is lit, over one expert episode."""
    import mujoco

    from univlat.sim.env import G1SkinEnv
    from univlat.sim.tasks import make_task

    task = make_task(task_name)
    env = G1SkinEnv(task)
    obs = env.reset(seed)
    m = env.model
    robot = m.body_rootid == m.body("pelvis").id
    floor = m.geom("floor").id
    wanted = {m.body(name).id for name in others}
    regions = {r.name: r.device for r in env.layout.regions}
    device_of = {mesh.body: regions[mesh.region] for mesh in env.skin.meshes}
    devices = sorted(set(device_of.values()))
    first = {d: obs[f"observation.tactile.{d}"].astype(np.float32) for d in devices}
    f6 = np.zeros(6)
    forces: dict[str, list[float]] = defaultdict(list)
    lit: dict[str, list[float]] = defaultdict(list)
    for step in range(env.max_steps):
        obs = env.step(task.expert(env))
        d = env.data
        for i in range(d.ncon):
            c = d.contact[i]
            if floor in (c.geom1, c.geom2):
                continue
            b1, b2 = int(m.geom_bodyid[c.geom1]), int(m.geom_bodyid[c.geom2])
            for body, other in ((b1, b2), (b2, b1)):
                if robot[body] and not robot[other] and (not wanted or other in wanted):
                    mujoco.mj_contactForce(m, d, i, f6)
                    name = m.body(body).name
                    forces[name] += [0.0] * (step + 1 - len(forces[name]))
                    forces[name][step] += abs(f6[0])
        for dev in devices:
            lit[dev].append(float((obs[f"observation.tactile.{dev}"] - first[dev]).max()))
        if task.done(env):
            break
    steps = step + 1
    out = {b: np.pad(np.asarray(f), (0, steps - len(f))) for b, f in forces.items()}
    return out, device_of, {d: np.asarray(v) for d, v in lit.items()}


def main() -> None:
    from univlat.sim.tasks import TASKS

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", choices=sorted(TASKS), required=True)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    p.add_argument("--with", dest="others", nargs="+", default=(), metavar="BODY",
                   help="only contacts with these bodies (default: any but the robot and floor)")
    p.add_argument("--counts", type=float, default=8.0,
                   help="counts above the first frame that mark a felt contact (default 8: 8x "
                   "the skin's noise std, 0.2 N)")
    args = p.parse_args()
    per_body: dict[str, list[np.ndarray]] = defaultdict(list)
    felt_body: dict[str, list[np.ndarray]] = defaultdict(list)
    any_sensed, any_contact, any_felt, total = [], [], [], 0
    skin_of: dict[str, str] = {}
    for seed in args.seeds:
        forces, device_of, lit = contact_by_body(args.task, seed, tuple(args.others))
        skin_of.update(device_of)
        steps = len(next(iter(lit.values())))
        total += steps
        sensed = np.zeros(steps, bool)
        contact = np.zeros(steps, bool)
        felt_any = np.zeros(steps, bool)  # a sensed body in contact and its skin lit
        for body, f in forces.items():
            on = f > CONTACT_N
            contact |= on
            dev = device_of.get(body)
            felt = lit[dev] >= args.counts if dev else np.zeros(steps, bool)
            if dev:
                sensed |= on
                felt_any |= on & felt
            per_body[body].append(f)
            felt_body[body].append(felt)
        any_sensed.append(sensed)
        any_contact.append(contact)
        any_felt.append(felt_any)
    contact, sensed = np.concatenate(any_contact), np.concatenate(any_sensed)
    felt_any = np.concatenate(any_felt)
    print(f"{args.task}, seeds {args.seeds}: {total} control steps, in contact in "
          f"{contact.sum()} ({contact.sum() / 50:.1f} s)")
    for body in sorted(per_body, key=lambda b: -sum((f > CONTACT_N).sum() for f in per_body[b])):
        f, felt = np.concatenate(per_body[body]), np.concatenate(felt_body[body])
        on = f > CONTACT_N
        if on.any():
            skin = (f"its skin ({skin_of[body]}) lit in {felt[on].mean():.0%}" if body in skin_of
                    else "no skin")
            print(f"  {body:24s} in contact {on.sum():6d} steps (median "
                  f"{np.median(f[on]):5.1f} N), {skin}")
    unsensed = contact & ~sensed
    print(f"  through a sensed body: {(contact & sensed).sum()} steps; through unsensed bodies "
          f"alone: {unsensed.sum()} ({unsensed.sum() / max(contact.sum(), 1):.0%} of the "
          f"contact steps); felt (a sensed body in contact, its skin lit): {felt_any.sum()} "
          f"({felt_any.sum() / max(contact.sum(), 1):.0%})")


if __name__ == "__main__":
    main()
