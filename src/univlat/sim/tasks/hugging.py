"""Human-Robot Hugging: walk up to a person, hug them gently, hold, release when they let go.

Scene: open floor and one person, a free, gravity-compensated 45 kg body whose torso is a
vertical capsule (radius 0.13 m or 0.17 m: the paper's participants, param `participant` 0 or
1; half-length 0.28 m, axis centre at 1.0 m, so the robot's chest and arms meet it) with a
cosmetic head and legs. The torso axis stands 0.7-1.1 m ahead of the robot's pelvis, up to 8 cm
to the side. "Clothing" is the torso's friction (0.4-1.0) and contact softness (solref time
constant 8-30 ms), fresh each episode. The person is held by a soft PD on position (600 N/m,
force capped at 150 N: a robot that walks into them shoves them) and on orientation (upright),
applied through `xfrc_applied`, like the scripted palm of `people.py`. Demonstrations use
participant 0 only, evaluation both, as in the paper: recordings run on
`demonstration_task()`, which is `HumanRobotHugging(participants=(0,))`.

Script: the embrace begins the first time both forearms touch the person at once (true contact
force above 1 N). From 0.3 s later the person leans 3 cm into the robot (over 0.5 s), so the
chest skin feels the hug, and loses it first when they leave. `hold_s` (3-5 s) after the
embrace began the person disengages: the PD target walks away from the robot (1.5 m/s^2 up to
a walking pace of 1.2 m/s, 3 m beyond where they stood) with the pull capped at 45 N, so arms
that stay closed are pulled on, not torn through. By the time the expert's arms are back at
nominal they are 1.35-1.4 m ahead, beyond any approach's start (0.7-1.1 m), so the end of an
episode does not look like its start to a policy without memory (at a 0.3 m/s leave they were
0.55 m ahead then, walking through the starts' range, and trained policies walked after them).

Expert (privileged: the person's true pose, the true chest-person distance, arm-person
clearance and contact forces, the script's disengage time): raise both arms into an open ring
(upper arms forward and out, yawed 1 rad) in the first second while walking up with lateral
correction, forward speed 1.2/s times the chest's distance to the person (at most 0.35 m/s, at
least 0.02 m/s), so it creeps the last centimetres. The speed is commanded as is, no ramp of the
expert's own: the decoder's base servo smooths it, and a ramp would be expert state that no
observation shows (a policy copying it from standing still creeps at the ramp's first step).
Touch, not distance, ends the walk: once the chest patch's taxels bear more than 2.5 N (the
force that patch's skin shows, not the torso link's: under a DART recording's waist noise the
torso sometimes meets the person first at the garment's top edge, 3 cm above the patch, where
the link bore up to 45 N and the skin read nothing, and the expert stopped without a cue), it
walks on for a person-like reaction delay of 0.2 s, then stops (the chest stays lightly in
contact, about 1-3 N, with a transient of up to ~25 N at first touch on the stiffest
clothing), so the chest skin lights before the arms move, the cue a policy needs to stop
walking. Then it closes each arm along a fixed path (shoulder
adduction plus elbow flexion), slowing from 1.2 to 0.25 of the path per second as the arm nears
the person, until its forearm presses with 4 N, then holds 8 N with a slow integral loop per
arm. The close is as fast as the force limit allows (at 1.5x these rates the forearms' impact
passes 60 N): its command leads the measured elbow by about 0.045 rad, where the half-speed
close's 0.02 rad was the size of a trained policy's command error and the policy stalled
mid-close. From the stop until it lets go it holds its base where the walk stopped (forward
speed -1.0/s times how far it is ahead of that point, at most 0.03 m/s): pushed on, it steps back,
a correction a DART demonstration records and a policy's small forward bias needs. 0.2 s after
the person starts to leave, it lets go (0.67 s) into a pose wider and lower than the ring it
approached with, and lowers its arms to nominal from there (1 s), standing where it hugged: no
state after the hug looks like the end of the walk-up (arms in the ring, the person near,
nothing touching), which a policy without memory could not tell apart.

DART (`dart_weights`): noise on the waist and arms during the walk-up until the chest touches;
during the embrace on the forward speed only, at 0.3 of sigma; none elsewhere (the grip is a
force loop that noise only breaks).

Policies trained for this task predict 8-token chunks (`action_horizon`, 0.16 s, under the
expert's 0.2 s reaction delay), so no chunk predicted before a touch holds what it triggers.

Success, in the paper's order; each criterion counts only once the one before it is possible
(no embrace: not gentle, not smooth; no disengagement: no release; no release: no stand):
- embrace (bilateral): both forearm sleeves (`*_elbow_link`) touch the person (> 1 N each)
  continuously for >= 1 s;
- gentle: total robot-person normal force never above 60 N (sampled at 50 Hz);
- smooth ("without large oscillatory motions", thresholds are this benchmark's choice): over
  the hold (0.5 s after the embrace begins until the disengagement) the fastest arm joint stays
  below 1.0 rad/s and each forearm's contact force has a standard deviation below 4 N;
- release: no arm link touches the person from 1.5 s after the disengagement to the end;
- stand ("return to stable standing"): by 4.5 s after the disengagement the robot has stood for
  1 s (ending no earlier than the release deadline) with base speed < 0.05 m/s, every waist and
  arm joint within 0.3 rad of nominal and no contact with the person;
- all within the paper's 30 s timeout. `done()` ends the episode when `stand` is met, or as
  soon as a criterion is lost (force above 60 N, an arm still touching after the release
  deadline, the standing deadline passed). The reason names the failed criteria and explains the
  first (a force-limit stop, which also cuts the embrace short, is explained first).

Interpretation and limits: the G1's arms are short, so for the wider participant the forearms
press the person's sides just in front of their widest line, a side embrace they could walk out
of; a robot that keeps its arms up while the person slips away passes `release` but fails the
`stand` deadline. The person never hugs back with arms of their own.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np

from univlat.sim.decoder import COMMAND_DIM, encode_command
from univlat.sim.robot import ARM_JOINTS, JOINT_NAMES, WAIST_JOINTS
from univlat.sim.skin import FOAM, GARMENT_CENTRE, GARMENT_HALF
from univlat.sim.tasks.base import Task, TaskResult

if TYPE_CHECKING:
    from univlat.sim.env import G1SkinEnv

PERSON = "hug_person"
TORSO_RADII = (0.13, 0.17)  # m, participant 0 and 1
TORSO_HALF_LENGTH = 0.28
TORSO_HEIGHT = 1.0  # m, capsule axis centre
PERSON_MASS = 45.0
PERSON_KP, PERSON_KD, PERSON_FMAX = 600.0, 250.0, 150.0
PERSON_ROT_KP, PERSON_ROT_KD = 300.0, 40.0
LEAN_M, LEAN_DELAY_S, LEAN_RAMP_S = 0.03, 0.3, 0.5  # the person leans into the embrace
RETREAT_SPEED, RETREAT_ACCEL, RETREAT_DIST, RETREAT_FMAX = 1.2, 1.5, 3.0, 45.0

CONTACT_N = 1.0  # a forearm "touches" above this
EMBRACE_S = 1.0
FORCE_LIMIT = 60.0
ARM_SPEED_LIMIT = 1.0  # rad/s, fastest arm joint
FORCE_STD_LIMIT = 4.0  # N per forearm over the hold
RELEASE_S = 1.5
STAND_S = 1.0
STAND_BY_S = 4.5  # s after the disengagement
STAND_SPEED = 0.05
STAND_JOINT_TOL = 0.3

# expert
GRIP_N = 8.0
# closing speed, of the open-to-closed path per second: gain times the arm's clearance, capped
CLOSE_GAIN, CLOSE_MIN, CLOSE_MAX = 8.0, 0.25, 1.2
REACTION_S = 0.2  # s, a person-like delay between feeling something and acting on it
CHEST_TOUCH_N = 2.5  # N on the chest patch's taxels: the chest has touched the person
APPROACH_GAIN, APPROACH_MAX = 1.2, 0.35  # forward speed = gain * chest gap, m/s, capped
APPROACH_CREEP = 0.02  # m/s, the slowest approach speed: walk on at this until touch
HOLD_GAIN, HOLD_MAX = 1.0, 0.03  # base held where the walk stopped: m/s per m, capped
BASE_DART_WEIGHT = 0.3  # DART noise on the forward speed during the embrace, of sigma
_CHEST_X = GARMENT_CENTRE[0] + GARMENT_HALF[0] + FOAM  # torso frame
# left-arm offsets (pitch, roll, yaw, elbow, wrist roll, pitch, yaw); right arm mirrored
_OPEN = np.array([-1.2, 0.7, 1.0, 0.3, 0.0, 0.0, 0.0])
_CLOSED = np.array([-1.2, -0.2, 1.0, 1.45, 0.0, 0.0, 0.0])
# letting go: the arms open wider and lower than the ring they approached with, so no state
# after the hug looks like the end of the walk-up (arms in the ring, the person near, no touch)
_LET_GO = np.array([-0.6, 1.0, 0.6, 0.3, 0.0, 0.0, 0.0])
_MIRROR = np.array([1.0, -1.0, -1.0, 1.0, -1.0, 1.0, -1.0])
_ARMS = np.array([JOINT_NAMES.index(j) for j in ARM_JOINTS])
_UPPER = np.array([JOINT_NAMES.index(j) for j in (*WAIST_JOINTS, *ARM_JOINTS)])
_ARM_LINKS = ("shoulder_yaw_link", "elbow_link", "wrist_roll_link", "wrist_pitch_link",
              "wrist_yaw_link")


class HumanRobotHugging(Task):
    name = "hugging"
    instruction = "Walk up to the person, gently hug them, hold briefly, and release."
    duration_s = 30.0
    # the embrace is force feedback: with decisions held 4 tokens the arms do not settle in
    # time, with 8 or more they squeeze past 60 N
    execute_tokens = 2
    # 0.16 s, shorter than the expert's REACTION_S (0.2 s): no chunk predicted before the chest
    # touches holds the stop and the close that touch triggers (at 40 tokens, 0.8 s, policies
    # closed on what they saw, before any touch)
    action_horizon = 8
    stage_names = ("embrace", "gentle", "smooth", "release", "stand")

    def __init__(self, participants: tuple[int, ...] = (0, 1)) -> None:
        """`participants`: which body sizes `sample` draws from ((0,) for demonstrations)."""
        self.participants = tuple(participants)

    def demonstration_task(self) -> HumanRobotHugging:
        """The paper's protocol: demonstrations with one participant, evaluation with two."""
        return HumanRobotHugging(participants=(0,))

    def dart_weights(self, env: G1SkinEnv) -> np.ndarray:
        """Noise on the waist and arms during the walk-up, until the chest touches: where a
        policy's raised arms drift from the open ring (its base labels already follow the
        gap). During the embrace on the forward speed only, a fraction of it: the labels then
        step back to where the walk stopped. Never on the grip, a force loop where noise
        squeezes the expert's own hugs past 60 N (BENCHMARKS.md)."""
        w = np.zeros(COMMAND_DIM)
        if self.phase == "approach" and self.touch_t is None:
            w[3:] = 1.0
        elif self.phase in ("close", "hold"):
            w[0] = BASE_DART_WEIGHT
        return w

    # ------------------------------------------------------------------ episode
    def sample(self, rng: np.random.Generator) -> dict[str, Any]:
        """Participant, where they stand, their clothing and how long they hold the hug."""
        participant = int(self.participants[int(rng.integers(len(self.participants)))])
        return {"participant": participant,
                "radius": TORSO_RADII[participant],
                "distance": float(rng.uniform(0.7, 1.1)),
                "lateral": float(rng.uniform(-0.08, 0.08)),
                "friction": float(rng.uniform(0.4, 1.0)),
                "softness": float(rng.uniform(0.008, 0.03)),
                "hold_s": float(rng.uniform(3.0, 5.0))}

    def build(self, spec: mujoco.MjSpec, params: dict[str, Any]) -> None:
        """The person: a colliding torso capsule of this episode's size and clothing."""
        r = params["radius"]
        body = spec.worldbody.add_body(name=PERSON, pos=[params["distance"], params["lateral"],
                                                         TORSO_HEIGHT], gravcomp=1.0)
        body.add_freejoint(name=PERSON)
        body.add_geom(name=PERSON, type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                      size=[r, TORSO_HALF_LENGTH, 0], mass=PERSON_MASS, condim=3,
                      friction=[params["friction"], 0.005, 0.0001],
                      solref=[params["softness"], 1.0], rgba=[0.3, 0.4, 0.7, 1])
        cosmetic = {"contype": 0, "conaffinity": 0, "density": 0, "rgba": [0.9, 0.75, 0.6, 1]}
        body.add_geom(name=f"{PERSON}_head", type=mujoco.mjtGeom.mjGEOM_SPHERE,
                      size=[0.1, 0, 0], pos=[0, 0, TORSO_HALF_LENGTH + r + 0.12], **cosmetic)
        for side in (-1, 1):
            body.add_geom(name=f"{PERSON}_leg{side:+d}", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                          fromto=[0, 0.08 * side, -TORSO_HALF_LENGTH, 0, 0.09 * side,
                                  -TORSO_HEIGHT + 0.05], size=[0.06, 0, 0], **cosmetic)

    def reset(self, env: G1SkinEnv, params: dict[str, Any], rng: np.random.Generator
              ) -> None:
        """Resolve ids, clear the script (no embrace yet), the log and the expert's state."""
        m = env.model
        self.params = params
        self.person = m.body(PERSON).id
        joint = m.joint(PERSON).id
        self.qadr, self.dadr = m.jnt_qposadr[joint], m.jnt_dofadr[joint]
        self.home = np.array([params["distance"], params["lateral"], TORSO_HEIGHT])
        self.forearm = {s: m.body(f"{s}_elbow_link").id for s in ("left", "right")}
        arm_ids = {m.body(f"{s}_{link}").id for s in ("left", "right") for link in _ARM_LINKS}
        self.arm_bodies = np.array(sorted(arm_ids))
        self.person_geom = m.geom(PERSON).id
        self.arm_geoms = {s: [g for g in range(m.ngeom) if m.geom_bodyid[g] in arm_ids
                              and m.body(m.geom_bodyid[g]).name.startswith(s)
                              and (m.geom_contype[g] or m.geom_conaffinity[g])]
                          for s in ("left", "right")}
        self._fromto = np.zeros(6)
        robot = np.zeros(m.nbody, bool)
        robot[1:] = True
        robot[self.person] = False
        self.robot_body = robot
        self.embrace_t: float | None = None
        self.disengage_t: float | None = None
        self._qerr, self._qinv, self._rv = np.zeros(4), np.zeros(4), np.zeros(3)
        self._f6 = np.zeros(6)
        self.log: dict[str, list] = {k: [] for k in (
            "t", "fl", "fr", "chest", "total", "arms_touch", "arm_speed", "base", "q_upper")}
        self.chest_felt = 0.0  # N on the chest patch's taxels, read only until the touch
        # expert state
        self.phase = "approach"
        self.grip = {"left": 0.0, "right": 0.0}
        self.let_go = 0.0  # 0: the approach's ring, 1: the wider, lower pose of letting go
        self.phase_t = 0.0
        self.vx = 0.0
        self.touch_t: float | None = None  # when the expert felt its chest touch the person
        self.stop_xy = np.zeros(2)  # where the walk stopped

    # ------------------------------------------------------------------ script
    def target(self, t: float) -> tuple[np.ndarray, float]:
        """The person's PD target and force cap at time t: stand, lean in, walk away."""
        if self.embrace_t is None:
            return self.home, PERSON_FMAX
        lean = LEAN_M * float(np.clip((t - self.embrace_t - LEAN_DELAY_S) / LEAN_RAMP_S, 0, 1))
        if t < self.disengage_t:
            return self.home - lean * self.away, PERSON_FMAX
        tau = t - self.disengage_t
        t_acc = RETREAT_SPEED / RETREAT_ACCEL
        if tau < t_acc:
            s = 0.5 * RETREAT_ACCEL * tau**2
        else:
            s = 0.5 * RETREAT_ACCEL * t_acc**2 + RETREAT_SPEED * (tau - t_acc)
        return self.home + (min(s, RETREAT_DIST) - LEAN_M) * self.away, RETREAT_FMAX

    def before_physics_step(self, env: G1SkinEnv) -> None:
        """The person's soft PD towards the script's target, upright (500 Hz)."""
        d = env.data
        goal, fmax = self.target(env.time)
        p = d.qpos[self.qadr : self.qadr + 3]
        v = d.qvel[self.dadr : self.dadr + 3]
        f = PERSON_KP * (goal - p) - PERSON_KD * v
        norm = float(np.linalg.norm(f))
        if norm > fmax:
            f *= fmax / norm
        mujoco.mju_negQuat(self._qinv, d.qpos[self.qadr + 3 : self.qadr + 7])
        mujoco.mju_mulQuat(self._qerr, np.array([1.0, 0, 0, 0]), self._qinv)
        mujoco.mju_quat2Vel(self._rv, self._qerr, 1.0)
        w = d.qvel[self.dadr + 3 : self.dadr + 6]  # body frame
        rot = d.xmat[self.person].reshape(3, 3)
        d.xfrc_applied[self.person, :3] = f
        d.xfrc_applied[self.person, 3:] = PERSON_ROT_KP * self._rv - PERSON_ROT_KD * (rot @ w)

    # ------------------------------------------------------------------ privileged state
    def _forces(self, env: G1SkinEnv) -> tuple[float, float, float, float, bool]:
        """Left forearm, right forearm, chest (torso link), total robot-person force; any arm
        link touching."""
        m, d = env.model, env.data
        fl = fr = fc = total = 0.0
        arms = False
        for i in range(d.ncon):
            c = d.contact[i]
            b1, b2 = m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]
            if self.person == b1:
                other = b2
            elif self.person == b2:
                other = b1
            else:
                continue
            if not self.robot_body[other]:
                continue
            mujoco.mj_contactForce(m, d, i, self._f6)
            f = abs(self._f6[0])
            total += f
            if other == self.forearm["left"]:
                fl += f
            elif other == self.forearm["right"]:
                fr += f
            elif other == env.handles.torso:
                fc += f
            if other in self.arm_bodies:
                arms = True
        return fl, fr, fc, total, arms

    @staticmethod
    def _chest_skin_force(env: G1SkinEnv, link_force: float) -> float:
        """What the chest patch's taxels bear (the touch its skin shows); the torso link's
        force where the simulation has no skin or the layout no chest patch."""
        if env.skin is None or "chest" not in env.layout.region_names:
            return link_force
        return env.skin.region_force(env.data, "chest")

    @staticmethod
    def _heading_frame(env: G1SkinEnv, point: np.ndarray) -> np.ndarray:
        """(forward, left) of a world (x, y) point from the pelvis, in its heading frame."""
        x, y, yaw = env.base_pose()
        c, s = math.cos(yaw), math.sin(yaw)
        dx, dy = point[0] - x, point[1] - y
        return np.array([c * dx + s * dy, -s * dx + c * dy])

    def person_in_robot_frame(self, env: G1SkinEnv) -> np.ndarray:
        """(x, y) of the person's torso axis in the pelvis heading frame."""
        return self._heading_frame(env, env.data.xpos[self.person])

    def chest_gap(self, env: G1SkinEnv) -> float:
        """Distance from the chest's skin to the person's torso surface along the heading."""
        d = env.data
        chest = d.xpos[env.handles.torso] + d.xmat[env.handles.torso].reshape(3, 3) @ np.array(
            [_CHEST_X, 0.0, 0.0])
        chest_fwd = self._heading_frame(env, chest)[0]
        return float(self.person_in_robot_frame(env)[0] - self.params["radius"] - chest_fwd)

    # ------------------------------------------------------------------ expert
    def _clearance(self, env: G1SkinEnv, side: str) -> float:
        """Smallest distance between this arm's colliders and the person, m."""
        m, d = env.model, env.data
        return min(mujoco.mj_geomDistance(m, d, g, self.person_geom, 0.5, self._fromto)
                   for g in self.arm_geoms[side])

    def _arm_token(self, blend_open: float, grip: dict[str, float], let_go: float = 0.0
                   ) -> tuple[np.ndarray, np.ndarray]:
        opened, closed = _OPEN, _CLOSED
        out = []
        for side in ("left", "right"):
            pose = blend_open * (opened + (closed - opened) * grip[side]
                                 + (_LET_GO - opened) * let_go)
            out.append(pose if side == "left" else pose * _MIRROR)
        return out[0], out[1]

    def expert(self, env: G1SkinEnv) -> np.ndarray:
        """Approach with arms opening, close to a gentle grip, release when they let go."""
        dt = 1.0 / 50
        t = env.time
        rel = self.person_in_robot_frame(env)
        gap = self.chest_gap(env)
        vy = float(np.clip(2.0 * rel[1], -0.15, 0.15))
        vx_goal = 0.0
        fl, fr = (self.log["fl"][-1], self.log["fr"][-1]) if self.log["t"] else (0.0, 0.0)
        raise_arms = 1.0
        if self.phase == "approach":
            raise_arms = min(1.0, t / 1.0)
            # slow down as the chest nears the person, but only touch says "stop"
            vx_goal = float(np.clip(APPROACH_GAIN * gap, APPROACH_CREEP, APPROACH_MAX))
            if self.touch_t is None and self.chest_felt > CHEST_TOUCH_N:
                self.touch_t = t
            if self.touch_t is not None and t >= self.touch_t + REACTION_S:
                vx_goal = 0.0
                if abs(self.vx) < 1e-6 and raise_arms >= 1.0:
                    self.phase, self.phase_t = "close", t
                    self.stop_xy = env.base_pose()[:2].copy()
        elif self.phase in ("close", "hold"):
            vy = 0.0
            # hold the base where the walk stopped: pushed on, it steps back, not on
            ahead = -self._heading_frame(env, self.stop_xy)[0]
            vx_goal = float(np.clip(-HOLD_GAIN * ahead, -HOLD_MAX, HOLD_MAX))
            for side, f in (("left", fl), ("right", fr)):
                if f < 0.5 * GRIP_N and self.phase == "close":
                    # slow down near the person: a stiff arm arriving fast is an impact
                    rate = float(np.clip(CLOSE_GAIN * self._clearance(env, side), CLOSE_MIN,
                                         CLOSE_MAX))
                else:
                    rate = float(np.clip(0.006 * (GRIP_N - f), -0.3, 0.3))
                self.grip[side] = float(np.clip(self.grip[side] + rate * dt, 0.0, 1.0))
            if min(fl, fr) > 0.5 * GRIP_N:
                self.phase = "hold"
            if self.disengage_t is not None and t >= self.disengage_t + REACTION_S:
                self.phase, self.phase_t = "release", t
        if self.phase == "release":
            for side in self.grip:
                self.grip[side] = max(0.0, self.grip[side] - 1.5 * dt)
            self.let_go = min(1.0, self.let_go + 1.5 * dt)
            if max(self.grip.values()) == 0.0 and self.let_go >= 1.0:
                self.phase, self.phase_t = "lower", t
        elif self.phase == "lower":
            vx_goal, vy = 0.0, 0.0
            raise_arms = max(0.0, 1.0 - (t - self.phase_t) / 1.0)
            if t - self.phase_t > 1.0:
                self.phase = "stand"
        elif self.phase == "stand":
            vy, raise_arms = 0.0, 0.0
        self.vx = vx_goal
        left, right = self._arm_token(raise_arms, self.grip, self.let_go)
        return encode_command(base_velocity=(self.vx, vy, 0.0), left_arm=left, right_arm=right)

    # ------------------------------------------------------------------ bookkeeping
    def after_control_step(self, env: G1SkinEnv) -> None:
        """Log true contact forces and robot state; start the script's clock at the embrace."""
        d = env.data
        fl, fr, fc, total, arms = self._forces(env)
        t = env.time
        if self.embrace_t is None and fl > CONTACT_N and fr > CONTACT_N:
            self.embrace_t = t
            self.disengage_t = t + self.params["hold_s"]
            away = d.xpos[self.person, :2] - env.base_pose()[:2]
            self.away = np.array([*(away / max(float(np.linalg.norm(away)), 1e-6)), 0.0])
        lg = self.log
        lg["t"].append(t)
        lg["fl"].append(fl)
        lg["fr"].append(fr)
        lg["chest"].append(fc)
        if self.phase == "approach" and self.touch_t is None:  # the only time it is asked
            self.chest_felt = self._chest_skin_force(env, fc)
        lg["total"].append(total)
        lg["arms_touch"].append(arms)
        qd = d.qvel[env.handles.qvel[_ARMS]]
        lg["arm_speed"].append(float(np.abs(qd).max()))
        lg["base"].append(env.base_pose())
        lg["q_upper"].append(d.qpos[env.handles.qpos[_UPPER]] - env.decoder.q_nominal[_UPPER])

    # ------------------------------------------------------------------ verdict
    def _checks(self) -> tuple[dict[str, bool], dict[str, str], dict[str, float]]:
        """Criteria in the paper's order, each gated on the one it follows (no embrace: not
        gentle, not smooth; no disengagement: no release; no release: no stand), with a note
        on why each failed, and the metrics."""
        lg = self.log
        t = np.asarray(lg["t"])
        fl, fr = np.asarray(lg["fl"]), np.asarray(lg["fr"])
        total = np.asarray(lg["total"])
        touch = np.asarray(lg["arms_touch"], bool)
        both = (fl > CONTACT_N) & (fr > CONTACT_N)
        run = best = 0
        for b in both:
            run = run + 1 if b else 0
            best = max(best, run)
        dt = 1.0 / 50
        metrics = {"embrace_s": best * dt, "peak_force_n": float(total.max(initial=0.0)),
                   "radius_m": float(self.params["radius"])}
        checks: dict[str, bool] = {}
        notes: dict[str, str] = {}
        checks["embrace"] = best * dt >= EMBRACE_S - 1e-9
        notes["embrace"] = f"both forearms in contact for at most {best * dt:.2f} s"
        checks["gentle"] = checks["embrace"] and metrics["peak_force_n"] <= FORCE_LIMIT
        notes["gentle"] = (f"peak force {metrics['peak_force_n']:.0f} N > {FORCE_LIMIT:.0f} N"
                           if checks["embrace"] else "no embrace")
        checks["smooth"], notes["smooth"] = False, "no embrace"
        if checks["embrace"] and self.embrace_t is not None:
            sel = (t >= self.embrace_t + 0.5) & (t < self.disengage_t)
            if sel.any():
                speed = float(np.max(np.asarray(lg["arm_speed"])[sel]))
                fstd = float(max(fl[sel].std(), fr[sel].std()))
                metrics["hold_arm_speed"], metrics["hold_force_std"] = speed, fstd
                checks["smooth"] = speed < ARM_SPEED_LIMIT and fstd < FORCE_STD_LIMIT
                notes["smooth"] = (f"hold arm speed {speed:.2f} rad/s, forearm force std "
                                   f"{fstd:.1f} N")
        checks["release"], notes["release"] = False, "the person never disengaged"
        if self.disengage_t is not None:
            after = t >= self.disengage_t + RELEASE_S
            notes["release"] = "episode ended before the release deadline"
            if after.any():
                checks["release"] = not touch[after].any()
                still = np.flatnonzero(touch)
                last = t[still[-1]] if still.size else self.disengage_t
                metrics["release_s"] = float(max(0.0, last - self.disengage_t))
                notes["release"] = (f"arms touched the person {metrics['release_s']:.2f} s "
                                    f"after they disengaged (limit {RELEASE_S} s)")
        checks["stand"], notes["stand"] = False, "not released"
        if checks["release"]:
            stand_t = self._stand_time(t, total, touch)
            deadline = self.disengage_t + STAND_BY_S
            checks["stand"] = stand_t is not None and stand_t <= deadline + 1e-9
            if stand_t is not None:
                metrics["stand_s"] = float(stand_t - self.disengage_t)
            notes["stand"] = (f"not standing still with arms down within {STAND_BY_S} s of "
                              "the disengagement")
        return checks, notes, metrics

    def _stand_time(self, t: np.ndarray, total: np.ndarray, touch: np.ndarray) -> float | None:
        """First time after the release deadline at which the robot has stood still for 1 s:
        base speed, upper-body joints near nominal, no contact with the person."""
        lg = self.log
        base = np.asarray(lg["base"])
        speed = np.zeros(len(t))
        speed[1:] = np.linalg.norm(np.diff(base[:, :2], axis=0), axis=1) * 50.0
        qdev = np.abs(np.asarray(lg["q_upper"])).max(axis=1)
        ok = (speed < STAND_SPEED) & (qdev < STAND_JOINT_TOL) & (total < CONTACT_N) & ~touch
        window = round(STAND_S * 50)
        bad = np.concatenate([[0], np.cumsum(~ok)])
        for i in range(window - 1, len(t)):
            if t[i] >= self.disengage_t + RELEASE_S and bad[i + 1] == bad[i + 1 - window]:
                return float(t[i])
        return None

    def done(self, env: G1SkinEnv) -> bool:
        """Stop once released and standing for 1 s, or when a criterion is already lost."""
        if not self.log["t"]:
            return False
        t = env.time
        if self.log["total"][-1] > FORCE_LIMIT:
            return True
        if self.disengage_t is None or t < self.disengage_t + RELEASE_S:
            return False
        if self.log["arms_touch"][-1] or t > self.disengage_t + STAND_BY_S:
            return True  # release missed, or the standing deadline passed
        checks, _, _ = self._checks()
        return checks["stand"]

    def evaluate(self, env: G1SkinEnv) -> TaskResult:
        """The criteria of the module docstring on the logged episode."""
        if len(self.log["t"]) < 10:
            return TaskResult(False, reason="episode too short")
        checks, notes, metrics = self._checks()
        failed = [k for k, ok in checks.items() if not ok]
        reason = "ok"
        if failed:
            # a force-limit stop also cuts the embrace short: name the force first
            first = ("gentle" if metrics["peak_force_n"] > FORCE_LIMIT else failed[0])
            if first == "gentle":
                notes["gentle"] = (f"peak force {metrics['peak_force_n']:.0f} N > "
                                   f"{FORCE_LIMIT:.0f} N")
            reason = f"failed: {', '.join(failed)} ({first}: {notes[first]})"
        return TaskResult(not failed, stages=checks, reason=reason, metrics=metrics)
