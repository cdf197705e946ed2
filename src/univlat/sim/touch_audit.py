"""Which of a task's contacts can the skin feel?

A policy can learn an expert's decision from touch only if the skin feels the contact that the
decision is taken on. The garment covers the torso and the two sleeves (upper arm and forearm);
the hands, the wrists and any accessory a task puts on them carry no skin. This audit runs a
task's expert. Per control step it sums each robot body's contact force with anything but the
robot and the floor, and notes whether that body's skin device is lit.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

CONTACT_N = 1.0  # N on a body in one control step: the body is in contact
# counts above the episode's first frame on one taxel that mark a felt touch: 8x the simulated
# skin's noise std (1 count), 0.2 N at its 40 counts per newton
TOUCH_COUNTS = 8.0


@dataclass
class EpisodeContacts:
    """One episode: per robot body, (T,) normal contact force; the skin device of each body
    that carries skin; per device, (T,) its largest reading above the first frame."""

    forces: dict[str, np.ndarray]
    device_of: dict[str, str]
    above: dict[str, np.ndarray]

    @property
    def steps(self) -> int:
        return len(next(iter(self.above.values())))


@dataclass(frozen=True)
class BodyContact:
    body: str
    device: str | None  # None: the body carries no skin
    steps: int  # control steps in contact
    median_n: float
    lit_steps: int  # of those, steps with its device lit


@dataclass(frozen=True)
class TouchAudit:
    task: str
    seeds: tuple[int, ...]
    steps: int
    contact_steps: int  # some body in contact
    unsensed_only_steps: int  # only bodies without skin in contact
    felt_steps: int  # a body with skin in contact and its device lit
    bodies: tuple[BodyContact, ...]  # most contact first


def record_contacts(task_name: str, seed: int, others: Sequence[str] = ()) -> EpisodeContacts:
    """Run the expert of `task_name` for one episode; `others` (body names) keeps only the
    contacts with those bodies."""
    import mujoco

    from univlat.sim.env import G1SkinEnv
    from univlat.sim.tasks import make_task

    task = make_task(task_name)
    env = G1SkinEnv(task)
    obs = env.reset(seed)
    m = env.model
    wanted = set()
    for name in others:
        body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)
        if body < 0:
            raise ValueError(f"--with: no body {name!r} in the {task_name} scene")
        wanted.add(body)
    robot = m.body_rootid == m.body("pelvis").id
    floor = m.geom("floor").id
    device = {r.name: r.device for r in env.layout.regions}
    device_of = {mesh.body: device[mesh.region] for mesh in env.skin.meshes}
    first = {d: obs[f"observation.tactile.{d}"].astype(np.float32)
             for d in set(device_of.values())}
    f6 = np.zeros(6)
    forces: dict[str, list[float]] = defaultdict(list)
    above: dict[str, list[float]] = defaultdict(list)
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
                    series = forces[m.body(body).name]
                    series += [0.0] * (step + 1 - len(series))
                    series[step] += abs(f6[0])
        for dev, base in first.items():
            above[dev].append(float((obs[f"observation.tactile.{dev}"] - base).max()))
        if task.done(env):
            break
    steps = step + 1
    return EpisodeContacts({b: np.pad(np.asarray(f), (0, steps - len(f)))
                            for b, f in forces.items()}, device_of,
                           {d: np.asarray(v) for d, v in above.items()})


def summarise(task: str, seeds: Sequence[int], episodes: Sequence[EpisodeContacts],
              counts: float = TOUCH_COUNTS) -> TouchAudit:
    """Pool the episodes' steps: per body, and for the robot as a whole."""
    per_body: dict[str, list[np.ndarray]] = defaultdict(list)
    lit_body: dict[str, list[np.ndarray]] = defaultdict(list)
    device_of: dict[str, str] = {}
    steps = contact_steps = unsensed_only = felt = 0
    for ep in episodes:
        device_of.update(ep.device_of)
        contact, sensed, felt_now = (np.zeros(ep.steps, bool) for _ in range(3))
        for body, f in ep.forces.items():
            on = f > CONTACT_N
            dev = ep.device_of.get(body)
            lit = ep.above[dev] >= counts if dev else np.zeros(ep.steps, bool)
            contact |= on
            if dev:
                sensed |= on
                felt_now |= on & lit
            per_body[body].append(f)
            lit_body[body].append(lit)
        steps += ep.steps
        contact_steps += int(contact.sum())
        unsensed_only += int((contact & ~sensed).sum())
        felt += int(felt_now.sum())
    bodies = []
    for body in per_body:
        f, lit = np.concatenate(per_body[body]), np.concatenate(lit_body[body])
        on = f > CONTACT_N
        if on.any():
            bodies.append(BodyContact(body, device_of.get(body), int(on.sum()),
                                      float(np.median(f[on])), int((on & lit).sum())))
    bodies.sort(key=lambda b: -b.steps)
    return TouchAudit(task, tuple(seeds), steps, contact_steps, unsensed_only, felt,
                      tuple(bodies))


def audit_expert(task: str, seeds: Sequence[int], others: Sequence[str] = (),
                 counts: float = TOUCH_COUNTS) -> TouchAudit:
    return summarise(task, seeds, [record_contacts(task, s, others) for s in seeds], counts)


def format_audit(a: TouchAudit) -> str:
    def share(n: int) -> str:
        return f"{n / a.contact_steps:.0%}" if a.contact_steps else "-"

    lines = [f"{a.task}, expert, seeds {list(a.seeds)}: {a.steps} control steps, "
             f"{a.contact_steps} in contact",
             "| body | steps in contact | median force | its skin lit |",
             "|---|---:|---:|---:|"]
    for b in a.bodies:
        lit = f"{b.lit_steps / b.steps:.0%} ({b.device})" if b.device else "no skin"
        lines.append(f"| {b.body} | {b.steps} | {b.median_n:.1f} N | {lit} |")
    lines.append(f"felt (a body with skin in contact, its skin lit): {a.felt_steps} steps "
                 f"({share(a.felt_steps)} of the contact steps); only bodies without skin in "
                 f"contact: {a.unsensed_only_steps} ({share(a.unsensed_only_steps)})")
    return "\n".join(lines)
