"""Basket Loading: take a basket at handover, hold it steady while it is loaded, give it back.

Scene. An open basket (primitive floor and four walls, 26 x 28 x 13 cm, 0.6 kg) with a flat rim
along the top of its left and right walls (5 cm wide, like a laundry basket's handles). Held, the
rims rest on the robot's forearms (level, pointing forward, along the outside of the side walls)
and the forearms press the side walls inward, so sleeves light up along their length and under
the rims; the back wall is 2 cm in front of the chest. Objects (primitives, free bodies): 1-3
light plastic bowls (discs, 0.05-0.1 kg) and, each with probability 0.8, a heavy object (box,
1.0-1.5 kg), a plastic bottle (capsule, lying, 0.4-0.6 kg) and a solid ceramic bowl (thick disc,
0.35-0.45 kg); at least 3 objects, in random order. Until placed they float out of the way,
collision-free (resting contacts would cost physics and skin time).

Script (the person is not modelled as a body: forces on the basket and objects, `xfrc_applied`).
The person carries the basket in from 0.45 m ahead (minimum-jerk, 1.5 s, starting at 1.0-2.0 s)
to the handover pose, rims 1.5 cm above the holding forearms, supporting it with a 6-DoF PD plus
its weight. The person lets go (support ramped out over 0.3 s; event "handover") once both arms
have pressed on the basket with >= 2 N each for 0.3 s, or 3 s after arrival whatever the robot
does. Then the objects, one by one, the first 1.0-2.5 s after the handover, then every 1.5-3.5 s:
the person brings each in 2 cm above the rim (or above the pile, if higher) at a random spot
over the floor and yaw and lowers it at 0.25 m/s, letting go when it touches the basket or the
pile (event "place:<kind>", at that moment: the load arrives then). 2.5-4 s after the last
placement the person takes the basket back (event "remove"): a PD on its pose (ramped in over
0.3 s, limited to 40 N beyond the weight of basket and contents) carrying it 0.45 m forward and
5 cm up in 1.2 s. `self.events` lists (time [s], name) of all of these, so skin traces can be
aligned with the loads; `metrics["events"]` counts them.

Expert (privileged: the script's timing, the basket's pose, true contact forces). Before the
handover a ready pose: forearms level at rim height minus ~3 cm, spread outward. 0.3 s after the
basket arrives it closes the arms (shoulder roll inward past the side walls, so they squeeze)
and raises them under the rims over 0.8 s. While holding it cancels the load's sag: the joint
torques of the vertical contact forces on each arm (J^T f), over the joint stiffness, times 1.5,
low-passed at 0.15 s, are added to the arm targets (a 2.5 kg load otherwise tips the PD forearms
~5 deg and drops the basket ~3 cm). 0.3 s after "remove" it opens (shoulders roll out, forearms
drop) over 0.5 s.

Success (paper: secure the basket after handover, keep it stable while objects are loaded, drop
neither it nor its contents, do not displace it substantially, release it when the person takes
it away; 60 s timeout). Measured here, in order (the numbers are this module's interpretation):
- "secured": 1.5 s after the handover the basket has not fallen, is within 6 cm of the handover
  pose and tilts less than 20 deg; its position then is the holding reference;
- "held": until "remove" the basket never falls (15 cm below the holding height), never moves
  more than 6 cm from the holding reference (world frame: walking away with it counts) and never
  tilts more than 20 deg; no placed object ever leaves the basket's footprint (1 cm margin) or
  goes below its floor, checked until the episode ends;
- "released": from 1.5 s after "remove" for 1 s no robot body touches the basket, the person has
  moved it >= 15 cm, and the robot has let go actively: by 1.5 s after "remove" both forearms
  are >= 5 cm from where they were when the person started pulling (a passive robot that keeps
  its holding pose while the basket is slid out does not count as releasing).
The episode ends early on any failure, or 2.5 s after "remove". A typical episode lasts 15-30 s
of the 60 s timeout.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np

from univlat.sim.decoder import encode_command
from univlat.sim.skin import FOAM, GARMENT_CENTRE, GARMENT_HALF
from univlat.sim.tasks.base import Task, TaskResult

if TYPE_CHECKING:
    from univlat.sim.env import G1SkinEnv

# --- basket geometry (basket frame: origin at the centre of the floor's underside) -------------
HALF_X, HALF_Y = 0.13, 0.14  # outer half-extents of the walls
WALL_H = 0.13
WALL_T = 0.004  # half-thickness of floor and walls
RIM_W = 0.025  # rim half-width (sticks out 5 cm beyond each side wall)
RIM_T = 0.006
BASKET_MASS = 0.6
GAP_CHEST = 0.02  # m between the chest's garment and the basket's back wall
HANDOVER_LIFT = 0.015  # the person presents the rims this far above the held height

# --- arm poses: left-arm offsets from nominal (pitch, roll, yaw, elbow, wrist r/p/y) -----------
READY = np.array([-0.4, 0.35, 0.0, -0.2, 0.0, 0.0, 0.2])
HOLD = np.array([-0.4, -0.07, 0.0, -0.4, 0.0, 0.0, 0.2])
OPEN = np.array([-0.1, 0.45, 0.0, 0.2, 0.0, 0.0, 0.0])
MIRROR = np.array([1.0, -1.0, -1.0, 1.0, -1.0, 1.0, -1.0])  # left offsets -> right offsets
FOREARM_TOP = 0.905  # m: forearm capsule top in HOLD, world, robot at the origin (measured)
REACTION_S = 0.3
SAG_TAU = 0.15  # s: low-pass of the expert's load compensation
SAG_GAIN = 1.5  # over-compensates the contact-force estimate (the wrists and the squeeze sag too)

# --- limits of the verdict ----------------------------------------------------------------------
DISPLACE_M = 0.06
SETTLE_S = 1.5  # after the handover: the holding pose displacement is measured from
TILT_RAD = math.radians(20.0)
FALL_M = 0.15
RELEASE_S = 1.5
RELEASE_CHECK_S = 1.0
TAKEN_M = 0.15
MARGIN = 0.01
OPENED_M = 0.05  # releasing: both forearms move this far out of the holding pose
FOREARM_MID = np.array([0.05, 0.0, -0.01])  # elbow_link frame
DROP_M = 0.02  # the person brings each object in this far above the rim or the pile ...
LOWER_V, LOWER_TIMEOUT_S = 0.25, 1.5  # ... and lowers it at this speed until it touches

# --- person -------------------------------------------------------------------------------------
APPROACH_S, APPROACH_M = 1.5, 0.45
LETGO_RAMP_S, LETGO_TIMEOUT_S, SECURE_N, SECURE_S = 0.3, 3.0, 2.0, 0.3
REMOVE_S, REMOVE_FWD, REMOVE_UP, REMOVE_LIMIT_N, REMOVE_RAMP_S = 1.2, 0.45, 0.05, 40.0, 0.3
KP, KD, KR, KW = 400.0, 40.0, 15.0, 1.0

# kind -> (geom type, size, mass range, colour)
OBJECTS: dict[str, tuple[int, tuple[float, ...], tuple[float, float], list[float]]] = {
    "light_bowl": (mujoco.mjtGeom.mjGEOM_CYLINDER, (0.05, 0.015), (0.05, 0.10),
                   [0.3, 0.6, 0.9, 1]),
    "heavy": (mujoco.mjtGeom.mjGEOM_BOX, (0.06, 0.045, 0.035), (1.0, 1.5), [0.4, 0.4, 0.4, 1]),
    "bottle": (mujoco.mjtGeom.mjGEOM_CAPSULE, (0.033, 0.07), (0.4, 0.6), [0.7, 0.9, 0.7, 1]),
    "ceramic_bowl": (mujoco.mjtGeom.mjGEOM_CYLINDER, (0.06, 0.03), (0.35, 0.45),
                     [0.95, 0.95, 0.9, 1]),
}


def _min_jerk(s: float) -> float:
    s = min(max(s, 0.0), 1.0)
    return s**3 * (10 - 15 * s + 6 * s**2)


def _vertical_half(gtype: int, size: np.ndarray, up: np.ndarray) -> float:
    """Vertical half-extent of a box, cylinder or capsule whose frame's third row is `up`."""
    if gtype == mujoco.mjtGeom.mjGEOM_BOX:
        return float(np.abs(up) @ size)
    if gtype == mujoco.mjtGeom.mjGEOM_CAPSULE:
        return float(abs(up[2]) * size[1] + size[0])
    return float(abs(up[2]) * size[1] + math.sqrt(max(0.0, 1.0 - up[2] ** 2)) * size[0])


class BasketLoading(Task):
    name = "basket"
    instruction = "Hold the basket steady while the person loads objects into it."
    duration_s = 60.0
    stage_names = ("secured", "held", "released")

    # ------------------------------------------------------------------ randomisation
    def sample(self, rng: np.random.Generator) -> dict[str, Any]:
        kinds = ["light_bowl"] * int(rng.integers(1, 4))
        kinds += [k for k in ("heavy", "bottle", "ceramic_bowl") if rng.random() < 0.8]
        while len(kinds) < 3:
            kinds.append("light_bowl")
        order = [kinds[i] for i in rng.permutation(len(kinds))]
        objects = []
        for kind in order:
            lo, hi = OBJECTS[kind][2]
            objects.append({"kind": kind, "mass": float(rng.uniform(lo, hi)),
                            "dx": float(rng.uniform(-0.05, 0.05)),
                            "dy": float(rng.uniform(-0.05, 0.05)),
                            "yaw": float(rng.uniform(-math.pi, math.pi)),
                            "delay": float(rng.uniform(1.0, 2.5) if not objects
                                           else rng.uniform(1.5, 3.5))})
        return {"arrive": float(rng.uniform(1.0, 2.0)), "objects": objects,
                "remove_delay": float(rng.uniform(2.5, 4.0))}

    # ------------------------------------------------------------------ scene
    def build(self, spec: mujoco.MjSpec, params: dict[str, Any]) -> None:
        body = spec.worldbody.add_body(name="basket", pos=[1.5, 0.0, 0.8])
        body.add_freejoint(name="basket")
        box = mujoco.mjtGeom.mjGEOM_BOX
        colour = [0.75, 0.55, 0.3, 1]
        parts = [  # (name, half-size, centre)
            ("floor", (HALF_X, HALF_Y, WALL_T), (0, 0, WALL_T)),
            ("wall_front", (WALL_T, HALF_Y, WALL_H / 2), (HALF_X - WALL_T, 0, WALL_H / 2)),
            ("wall_back", (WALL_T, HALF_Y, WALL_H / 2), (-HALF_X + WALL_T, 0, WALL_H / 2)),
            ("wall_left", (HALF_X, WALL_T, WALL_H / 2), (0, HALF_Y - WALL_T, WALL_H / 2)),
            ("wall_right", (HALF_X, WALL_T, WALL_H / 2), (0, -HALF_Y + WALL_T, WALL_H / 2)),
            ("rim_left", (HALF_X - 0.01, RIM_W, RIM_T), (0, HALF_Y + RIM_W, WALL_H - RIM_T)),
            ("rim_right", (HALF_X - 0.01, RIM_W, RIM_T), (0, -HALF_Y - RIM_W, WALL_H - RIM_T)),
        ]
        volumes = [8 * np.prod(h) for _, h, _ in parts]
        for (name, half, centre), vol in zip(parts, volumes, strict=True):
            body.add_geom(name=f"basket_{name}", type=box, size=list(half), pos=list(centre),
                          mass=BASKET_MASS * vol / sum(volumes), rgba=colour, condim=3,
                          friction=[1.0, 0.01, 0.001])
        for i, obj in enumerate(params["objects"]):
            gtype, size, _, rgba = OBJECTS[obj["kind"]]
            # parked out of the way, floating and collision-free until the person places it:
            # resting contacts anywhere cost physics and skin time
            b = spec.worldbody.add_body(name=f"object_{i}", pos=[-1.5, 0.4 * i - 1.0, 0.5],
                                        gravcomp=1.0)
            b.add_freejoint(name=f"object_{i}")
            b.add_geom(name=f"object_{i}", type=gtype, size=list(size) + [0] * (3 - len(size)),
                       mass=obj["mass"], rgba=rgba, condim=3, friction=[0.8, 0.01, 0.001],
                       contype=0, conaffinity=0)

    # ------------------------------------------------------------------ episode state
    def reset(self, env: G1SkinEnv, params: dict[str, Any], rng: np.random.Generator) -> None:
        m, d = env.model, env.data
        self.params = params
        self.basket = m.body("basket").id
        jnt = m.joint("basket").id
        self.bq, self.bv = m.jnt_qposadr[jnt], m.jnt_dofadr[jnt]
        self.objects = []
        for i, obj in enumerate(params["objects"]):
            j = m.joint(f"object_{i}").id
            self.objects.append((m.body(f"object_{i}").id, m.jnt_qposadr[j], m.jnt_dofadr[j],
                                 obj))
        self.geom_of = {m.geom_bodyid[m.geom(f"object_{i}").id]: m.geom(f"object_{i}").id
                        for i in range(len(self.objects))}
        side = {"left": set(), "right": set()}
        for b in range(m.nbody):
            name = m.body(b).name
            for s in side:
                if name.startswith(f"{s}_shoulder") or name.startswith(f"{s}_elbow") or \
                        name.startswith(f"{s}_wrist"):
                    side[s].add(b)
        self.arm_bodies = side
        self.robot_bodies = set(side["left"]) | set(side["right"]) | {env.handles.torso}
        root = m.body_rootid
        self.robot_bodies |= {b for b in range(m.nbody) if root[b] == root[env.handles.pelvis]}

        # designed holding pose (robot at the origin, torso upright): back wall GAP_CHEST in
        # front of the garment, rims resting on the forearms of HOLD
        mujoco.mj_kinematics(m, d)
        torso = d.xpos[env.handles.torso]
        chest_x = torso[0] + GARMENT_CENTRE[0] + GARMENT_HALF[0] + FOAM
        self.hold_pos = np.array([chest_x + GAP_CHEST + HALF_X, 0.0,
                                  FOREARM_TOP - (WALL_H - 2 * RIM_T)])
        self.handover_pos = self.hold_pos + np.array([0.0, 0.0, HANDOVER_LIFT])
        self.start_pos = self.handover_pos + np.array([APPROACH_M, 0.0, 0.0])
        d.qpos[self.bq : self.bq + 3] = self.start_pos
        d.qpos[self.bq + 3 : self.bq + 7] = [1, 0, 0, 0]
        self.weight = float(m.body_subtreemass[self.basket]) * 9.81

        # script state
        self.t_arrive = params["arrive"] + APPROACH_S
        self.t_letgo: float | None = None
        self.t_remove: float | None = None
        self.place_times: list[float] = []
        self.placed: list[bool] = [False] * len(self.objects)
        self.secure_since: float | None = None
        self.lowering: int | None = None  # object the person is lowering in
        self.lower_since = 0.0
        self.lower_xy = np.zeros(2)
        self.remove_from = np.zeros(3)
        self.events: list[tuple[float, str]] = []
        # expert state
        self.sag = np.zeros((2, 7))  # rad, left and right arm
        self._jac = np.zeros((3, m.nv))
        self.arm_dofs = (env.handles.qvel[15:22], env.handles.qvel[22:29])
        self.arm_kp = np.stack([m.actuator_gainprm[env.handles.actuators[15:22], 0],
                                m.actuator_gainprm[env.handles.actuators[22:29], 0]])
        # verdict bookkeeping
        self.log_t: list[float] = []
        self.log_pos: list[np.ndarray] = []
        self.log_tilt: list[float] = []
        self.log_contact: list[float] = []
        self.lost: str | None = None
        self.fell_at: float | None = None
        self.ref_pos: np.ndarray | None = None  # where the robot holds it, SETTLE_S after
        self.secured = False
        self.forearms = (m.body("left_elbow_link").id, m.body("right_elbow_link").id)
        self.forearm_at_remove: np.ndarray | None = None
        self.arms_opened: float | None = None  # m the nearer forearm moved by the check

    # ------------------------------------------------------------------ script
    def _schedule(self) -> None:
        """Object times and the removal follow the (robot-dependent) handover time."""
        t = self.t_letgo
        self.place_times = []
        for obj in self.params["objects"]:
            t += obj["delay"]
            self.place_times.append(t)
        self.t_remove = t + self.params["remove_delay"]

    def _person_force(self, env: G1SkinEnv, target: np.ndarray, ff: float, scale: float,
                      limit: float | None = None) -> None:
        d = env.data
        pos = d.xpos[self.basket]
        vel = d.qvel[self.bv : self.bv + 3]
        f = KP * (target - pos) - KD * vel
        if limit is not None and np.linalg.norm(f) > limit:
            f *= limit / np.linalg.norm(f)
        f[2] += ff
        quat = d.xquat[self.basket]
        qinv, qerr, rv = np.zeros(4), np.zeros(4), np.zeros(3)
        mujoco.mju_negQuat(qinv, quat)
        mujoco.mju_mulQuat(qerr, np.array([1.0, 0, 0, 0]), qinv)
        mujoco.mju_quat2Vel(rv, qerr, 1.0)
        w = d.xmat[self.basket].reshape(3, 3) @ d.qvel[self.bv + 3 : self.bv + 6]
        d.xfrc_applied[self.basket, :3] = scale * f
        d.xfrc_applied[self.basket, 3:] = scale * (KR * rv - KW * w)

    def _load_weight(self, env: G1SkinEnv) -> float:
        """Weight the person feels: basket plus every placed object still inside."""
        total = self.weight
        for (body, _, _, obj), placed in zip(self.objects, self.placed, strict=True):
            if placed and self._inside(env, body):
                total += obj["mass"] * 9.81
        return total

    def _inside(self, env: G1SkinEnv, body: int) -> bool:
        d = env.data
        rot = d.xmat[self.basket].reshape(3, 3)
        local = rot.T @ (d.xpos[body] - d.xpos[self.basket])
        return bool(abs(local[0]) < HALF_X + MARGIN and abs(local[1]) < HALF_Y + MARGIN
                    and local[2] > -MARGIN)

    def _place(self, env: G1SkinEnv, i: int) -> None:
        """The person puts object i in: at rest, DROP_M above the rim or the pile under it."""
        m, d = env.model, env.data
        body, qa, va, obj = self.objects[i]
        yaw = obj["yaw"]
        q = np.array([math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)])
        if obj["kind"] == "bottle":  # lying down: capsule axis horizontal
            tilt = np.array([math.cos(math.pi / 4), math.sin(math.pi / 4), 0, 0])
            mujoco.mju_mulQuat(q, q.copy(), tilt)
        d.qpos[qa + 3 : qa + 7] = q
        rot = d.xmat[self.basket].reshape(3, 3)
        top = d.xpos[self.basket][2] + WALL_H
        for (b, _, _, _), placed in zip(self.objects, self.placed, strict=True):
            if placed:
                g = self.geom_of[b]
                up = d.geom_xmat[g].reshape(3, 3)[2]
                top = max(top, d.geom_xpos[g][2] + _vertical_half(m.geom_type[g],
                                                                   m.geom_size[g], up))
        centre = d.xpos[self.basket] + rot @ np.array([obj["dx"], obj["dy"], 0.0])
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, q)
        g = self.geom_of[body]
        half = _vertical_half(m.geom_type[g], m.geom_size[g], mat.reshape(3, 3)[2])
        d.qpos[qa : qa + 3] = [centre[0], centre[1], top + DROP_M + half]
        d.qvel[va : va + 6] = 0
        m.body_gravcomp[body] = 0.0
        m.geom_contype[g] = m.geom_conaffinity[g] = 1
        m.body_contype[body] = m.body_conaffinity[body] = 1  # the broadphase filter
        self.placed[i] = True
        self.lowering, self.lower_since = i, env.time
        self.lower_xy = d.qpos[qa : qa + 2].copy()

    def _lower(self, env: G1SkinEnv) -> None:
        """The person's hand lowers the object being placed at LOWER_V, level and in place."""
        d = env.data
        body, _, va, obj = self.objects[self.lowering]
        vel = d.qvel[va : va + 3]
        mass = obj["mass"]
        f = np.zeros(6)
        f[:2] = mass * (400.0 * (self.lower_xy - d.xpos[body][:2]) - 40.0 * vel[:2])
        f[2] = mass * (9.81 + 40.0 * (-LOWER_V - vel[2]))
        f[3:] = -0.02 * (d.xmat[body].reshape(3, 3) @ d.qvel[va + 3 : va + 6])
        d.xfrc_applied[body] = f

    def _lowered(self, env: G1SkinEnv) -> bool:
        """The object being placed touches the basket or the pile (or the person gives up)."""
        m, d = env.model, env.data
        body = self.objects[self.lowering][0]
        if env.time - self.lower_since > LOWER_TIMEOUT_S:
            return True
        for i in range(d.ncon):
            c = d.contact[i]
            if body in (m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]):
                return True
        return False

    def before_physics_step(self, env: G1SkinEnv) -> None:
        """The person: carry in and present, let go, place objects, take the basket back."""
        t = env.time
        if self.t_letgo is None:  # carrying in, presenting
            s = _min_jerk((t - self.params["arrive"]) / APPROACH_S)
            target = self.start_pos + s * (self.handover_pos - self.start_pos)
            self._person_force(env, target, self.weight, 1.0)
            return
        if t < self.t_letgo + LETGO_RAMP_S:
            scale = 1.0 - (t - self.t_letgo) / LETGO_RAMP_S
            self._person_force(env, self.handover_pos, self.weight, scale)
        elif t < self.t_remove:
            env.data.xfrc_applied[self.basket] = 0
        else:
            if not self.events or self.events[-1][1] != "remove":
                self.remove_from = env.data.xpos[self.basket].copy()
                self.events.append((round(t, 3), "remove"))
            s = _min_jerk((t - self.t_remove) / REMOVE_S)
            target = self.remove_from + s * np.array([REMOVE_FWD, 0.0, REMOVE_UP])
            scale = min(1.0, (t - self.t_remove) / REMOVE_RAMP_S)
            self._person_force(env, target, self._load_weight(env), scale, REMOVE_LIMIT_N)
        if self.lowering is not None:
            self._lower(env)
        for i, t_place in enumerate(self.place_times):
            if not self.placed[i] and t >= t_place and self.lowering is None:
                self._place(env, i)

    # ------------------------------------------------------------------ expert
    def expert(self, env: G1SkinEnv) -> np.ndarray:
        """Ready, close and lift at the handover, cancel the load's sag while holding, open at
        the removal."""
        t = env.time
        if t < self.t_arrive + REACTION_S:
            s = _min_jerk(t / 1.0)
            left, right = s * READY, s * READY * MIRROR
        elif self.t_remove is None or t < self.t_remove + REACTION_S:
            s = _min_jerk((t - self.t_arrive - REACTION_S) / 0.8)
            if self.t_letgo is not None:
                self._update_sag(env)
            pose = READY + s * (HOLD - READY)
            left, right = pose - self.sag[0], pose * MIRROR - self.sag[1]
        else:
            s = _min_jerk((t - self.t_remove - REACTION_S) / 0.5)
            left = (1 - s) * (HOLD - self.sag[0]) + s * OPEN
            right = (1 - s) * (HOLD * MIRROR - self.sag[1]) + s * OPEN * MIRROR
        return encode_command(left_arm=left, right_arm=right)

    def _update_sag(self, env: G1SkinEnv) -> None:
        """Joint deflection the basket's weight causes: J^T of the vertical contact forces on
        each arm over the joint stiffness, low-passed (a stiffening arm, not a force loop)."""
        m, d = env.model, env.data
        tau = np.zeros((2, 7))
        f6 = np.zeros(6)
        for i, c, other in env.contacts_with(self.basket):
            b1 = m.geom_bodyid[c.geom1]
            side = (0 if other in self.arm_bodies["left"] else
                    1 if other in self.arm_bodies["right"] else -1)
            if side < 0:
                continue
            mujoco.mj_contactForce(m, d, i, f6)
            fz = (c.frame.reshape(3, 3).T @ f6[:3])[2] * (1.0 if b1 == self.basket else -1.0)
            mujoco.mj_jac(m, d, self._jac, None, c.pos, other)
            tau[side] += self._jac[2, self.arm_dofs[side]] * fz
        alpha = 0.02 / (SAG_TAU + 0.02)
        self.sag += alpha * (SAG_GAIN * tau / self.arm_kp - self.sag)

    # ------------------------------------------------------------------ bookkeeping
    def _contacts(self, env: G1SkinEnv) -> tuple[float, float, float]:
        """Normal force between the basket and the left arm, right arm, whole robot (N)."""
        m, d = env.model, env.data
        f6 = np.zeros(6)
        left = right = total = 0.0
        for i, _, other in env.contacts_with(self.basket):
            if other not in self.robot_bodies:
                continue
            mujoco.mj_contactForce(m, d, i, f6)
            f = abs(f6[0])
            total += f
            if other in self.arm_bodies["left"]:
                left += f
            elif other in self.arm_bodies["right"]:
                right += f
        return left, right, total

    def _forearm_points(self, env: G1SkinEnv) -> np.ndarray:
        """(2, 3) mid-forearm points (world), left and right."""
        d = env.data
        return np.stack([d.xpos[b] + d.xmat[b].reshape(3, 3) @ FOREARM_MID
                         for b in self.forearms])

    def after_control_step(self, env: G1SkinEnv) -> None:
        """The person's decisions that need contacts (let go, release an object) and the log."""
        t, d = env.time, env.data
        left, right, total = self._contacts(env)
        if self.t_letgo is None and t >= self.t_arrive:
            if left >= SECURE_N and right >= SECURE_N:
                self.secure_since = self.secure_since if self.secure_since is not None else t
            else:
                self.secure_since = None
            secured = self.secure_since is not None and t - self.secure_since >= SECURE_S
            if secured or t >= self.t_arrive + LETGO_TIMEOUT_S:
                self.t_letgo = t
                self.events.append((round(t, 3), "handover"))
                self._schedule()
        if self.lowering is not None and self._lowered(env):
            body, _, _, obj = self.objects[self.lowering]
            d.xfrc_applied[body] = 0
            self.events.append((round(t, 3), f"place:{obj['kind']}"))
            self.lowering = None
        pos = d.xpos[self.basket].copy()
        up = d.xmat[self.basket].reshape(3, 3)[:, 2]
        self.log_t.append(t)
        self.log_pos.append(pos)
        self.log_tilt.append(float(math.acos(min(1.0, max(-1.0, up[2])))))
        self.log_contact.append(total)
        if self.lost is None:
            for (body, _, _, obj), placed in zip(self.objects, self.placed, strict=True):
                if placed and not self._inside(env, body):
                    self.lost = obj["kind"]
                    break
        if self.fell_at is None and pos[2] < self.hold_pos[2] - FALL_M:
            self.fell_at = t
        if self.t_remove is not None and t >= self.t_remove:
            if self.forearm_at_remove is None:
                self.forearm_at_remove = self._forearm_points(env)
            elif self.arms_opened is None and t >= self.t_remove + RELEASE_S:
                moved = np.linalg.norm(self._forearm_points(env) - self.forearm_at_remove, axis=1)
                self.arms_opened = float(moved.min())
        if self.ref_pos is None and self.t_letgo is not None and t >= self.t_letgo + SETTLE_S:
            self.ref_pos = pos
            self.secured = bool(np.linalg.norm(pos - self.handover_pos) <= DISPLACE_M
                                and self.log_tilt[-1] <= TILT_RAD and self.fell_at is None)

    # ------------------------------------------------------------------ verdict
    def _verdict(self, env: G1SkinEnv) -> tuple[dict[str, bool], str, dict[str, float]]:
        t = np.asarray(self.log_t)
        pos = np.asarray(self.log_pos).reshape(-1, 3)
        tilt = np.asarray(self.log_tilt)
        contact = np.asarray(self.log_contact)
        stages = dict.fromkeys(self.stage_names, False)
        metrics: dict[str, float] = {"events": float(len(self.events)),
                                     "objects": float(len(self.objects)),
                                     "placed": float(sum(self.placed)),
                                     "load_kg": float(sum(o["mass"] for o in
                                                          self.params["objects"]))}
        end_hold = self.t_remove if self.t_remove is not None else np.inf
        if self.fell_at is not None and self.fell_at < end_hold:
            when = "" if self.t_letgo is not None else " (before the handover)"
            return stages, f"failed: basket dropped at {self.fell_at:.1f}s{when}", metrics
        if self.t_letgo is None or len(t) == 0:
            return stages, "failed: no handover", metrics
        metrics["handover_s"] = self.t_letgo
        if self.ref_pos is None:
            return stages, "failed: episode ended before the basket was secured", metrics
        off = float(np.linalg.norm(self.ref_pos - self.handover_pos))
        metrics["hold_offset_m"] = off
        if not self.secured:
            return stages, (f"failed: not secured ({off:.3f} m from the handover pose "
                            f"{SETTLE_S:.1f} s after the handover)"), metrics
        dist = np.linalg.norm(pos - self.ref_pos, axis=1)
        during = (t >= self.t_letgo + SETTLE_S) & (t < end_hold)
        if during.any():
            metrics["max_displacement_m"] = float(dist[during].max())
            metrics["max_tilt_deg"] = float(np.degrees(tilt[during].max()))
        stages["secured"] = True
        if self.lost is not None:
            return stages, f"failed: object left the basket ({self.lost})", metrics
        bad = during & ((dist > DISPLACE_M) | (tilt > TILT_RAD))
        if bad.any():
            tb = float(t[bad][0])
            return stages, (f"failed: basket displaced at {tb:.1f}s ({dist[bad][0]:.3f} m, "
                            f"{math.degrees(tilt[bad][0]):.0f} deg)"), metrics
        if self.t_remove is None or t[-1] < self.t_remove:
            return stages, "failed: timeout before the removal", metrics
        stages["held"] = True
        a, b = self.t_remove + RELEASE_S, self.t_remove + RELEASE_S + RELEASE_CHECK_S
        after = t >= self.t_remove
        touching = after & (contact > 0.0)
        metrics["release_s"] = (float(t[touching][-1] - self.t_remove) if touching.any()
                                else 0.0)
        if t[-1] < b - 0.03:
            return stages, "failed: episode ended before the release check", metrics
        window = (t >= a) & (t <= b)
        moved = float(np.linalg.norm(pos[window][-1] - self.remove_from))
        metrics["taken_m"] = moved
        if (contact[window] > 0.0).any():
            return stages, (f"failed: not released (still touching {RELEASE_S:.1f} s after "
                            "the person pulls)"), metrics
        if moved < TAKEN_M:
            return stages, f"failed: not released (basket moved only {moved:.2f} m)", metrics
        opened = self.arms_opened if self.arms_opened is not None else 0.0
        metrics["arms_opened_m"] = opened
        if opened < OPENED_M:
            return stages, (f"failed: not released (arms still in the holding pose, moved "
                            f"{opened:.3f} m by {RELEASE_S:.1f} s after the pull)"), metrics
        stages["released"] = True
        return stages, "ok", metrics

    def evaluate(self, env: G1SkinEnv) -> TaskResult:
        """Secured, held, released (see the module docstring); the reason names the first
        criterion that failed."""
        stages, reason, metrics = self._verdict(env)
        return TaskResult(all(stages.values()) and reason == "ok", stages, reason, metrics)

    def done(self, env: G1SkinEnv) -> bool:
        """Any failure of the hold ends the episode; success ends it after the release check."""
        t = env.time
        if self.lost is not None:
            return True
        if self.fell_at is not None and (self.t_remove is None or self.fell_at < self.t_remove):
            return True
        if self.ref_pos is not None and (self.t_remove is None or t < self.t_remove):
            if not self.secured:
                return True
            pos, tilt = self.log_pos[-1], self.log_tilt[-1]
            if np.linalg.norm(pos - self.ref_pos) > DISPLACE_M or tilt > TILT_RAD:
                return True
        return self.t_remove is not None and t >= self.t_remove + RELEASE_S + RELEASE_CHECK_S
