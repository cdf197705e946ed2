"""Composed Cleanup: sweep rubbish into a box, hug-lift the box, carry it to a bin, drop it in.

Paper: household rubbish lies on a table of fixed geometry; three sequential stages, (1) sweep
all rubbish into the adjacent box without omission or dropping, (2) secure and lift the box with
both arms, (3) carry it to the designated position beside the black waste bin; 180 s rollout.
Dropping the box into the bin is needed for end-to-end success but is not a scored stage.

Scene (world frame, metres; all primitives; static except the rubbish and the box):

- high table (fixed): top at z = 0.89, x 0.12..0.62, y -0.30..0.32;
- lower table (fixed) on the robot's right: top at 0.67, x 0.06..0.60, y -0.78..-0.31;
- storage box (free, 0.40 kg, open top, outer 0.34 x 0.28 x 0.18, 12 mm walls) on the lower
  table, its +y wall 5 mm from the high table's edge and its rim (0.85) 4 cm below the high
  table's top, so rubbish pushed off that edge falls in; centre jittered by up to 2 cm;
- 3-5 pieces of rubbish (free, 10-50 g: small boxes, paper balls with rolling friction, upright
  cans; 3-6 cm tall) at random, non-overlapping spots in x 0.21..0.32, y -0.18..0.22;
- a black bin (static open "cylinder": floor disc and 12 wall slabs, inner radius 0.30, rim at
  0.50) at a designated spot (the paper's "designated position beside the black waste bin"):
  2.0 +- 0.1 m from the box at a bearing of 245 +- 5 deg (away from the tables). It stands
  behind the robot when the carry begins, out of the head camera's view, so the way and the
  amount to turn must be the same in every episode: with the bearing drawn from 190-300 deg
  the expert turned left in 73 % of episodes and right in 27 %, by 77-180 deg, a choice made on
  privileged state that no observation showed;
- the robot starts 0.45-0.55 m back from the high table (its hands start below the table top),
  +-5 cm sideways, heading +-0.1 rad.

Grip model (an interpretation, `univlat.sim.tasks.forearm_grip`): the G1's fingerless hands
lift the box by squeezing it between the forearms, and while both press it with >= 8 N (true
contact force) for 0.2 s a stiff spring-damper holds it to them, until either presses < 2.7 N.
Any policy that squeezes with both arms gets the same grip.

Expert (privileged poses and contact forces, never the skin): a state machine. Raise the left
forearm level over the table (the right arm held out to the side, above everything), walk in,
lower it onto the table beyond the rubbish and side-step right at 0.10 m/s so the forearm
sweeps every piece off the edge into the box; lift the arm, step back, turn to face +y, walk to
the box's -y side (its +y wall is flush with the high table), lower both arms outside its +-x
walls, squeeze (until both arms press > 4 N), swing the arms up 1 rad at the shoulders (elbows
bent as much, so the forearms keep their slope) while stepping back 0.17 m, back away, turn to
the bin, walk until the box is over its centre, and open the arms so the box drops in. Arm poses
come from a small damped-least-squares IK on a scratch copy of the model, once per episode.
The squeeze lands on the wrist-pitch links (median 45 N a side), which carry no skin: the
sleeves never touch the box, and the skin is lit in 20 % of the expert's contact steps (the
sweep's forearm on the table; `univlat sim touch --task cleanup --seeds 0 1`).
A DART recording (the benchmark's) overturns the turn to the bin in half its episodes
(`overturn`): after a drawn pause, what is executed turns on past the bin's heading for a
drawn time while the labels are the expert's way back, the correction trained policies that
start turning again need (BENCHMARKS.md, "Cleanup: a turn that starts again").

Verdict (checked every control step, latched; stages are sequential: one counts only once the
previous one has):

- a piece is *in the box* when its centre is inside the box's inner walls (box frame, 5 mm
  slack) between the box floor and 5 cm above the rim; *in the bin* when it is inside the bin's
  inner radius below 5 cm above its rim; *lost* when it is in neither and more than 10 cm below
  the high table's top (beside the box, on the floor, falling) for 0.3 s;
- `sweep`: every piece in the box at once, all slower than 0.1 m/s, none ever lost, the box
  still standing on the lower table within 10 cm of where it started;
- `lift`: the box held for 1 s without a break: bottom >= 4 cm above the lower table, touched
  by the left and by the right arm (upper arm, forearm or hand), touching nothing but the arms,
  the chest and rubbish, tilted < 30 deg;
- `carry`: held as for `lift` (bottom >= 0.3 m above the floor instead) with its centre within
  0.45 m (bin outer radius + 0.13) of the bin's axis, no piece lost;
- success: all three stages, then the box and every piece inside the bin, all slower than
  0.05 m/s for 0.5 s. "The box with its contents" is read as: rubbish that tumbles out of the
  box but stays inside the bin still counts.

`done()` ends the episode on success (settled) or when something cannot be undone: a piece
lost, or the box outside the bin with its bottom more than 10 cm below the lower table's top
for 0.3 s. The reason names the first failure, else the first stage not reached.
"""

from __future__ import annotations

import math
from typing import Any

import mujoco
import numpy as np

from univlat.sim.decoder import BASE_SCALE, encode_command
from univlat.sim.robot import JOINT_NAMES
from univlat.sim.tasks.arm_ik import ArmIK
from univlat.sim.tasks.base import Latch, Task, TaskResult
from univlat.sim.tasks.forearm_grip import ForearmGrip
from univlat.sim.tasks.overturn import Overturn

# ---------------------------------------------------------------- scene geometry (metres)
HIGH_TOP = 0.89
HIGH_X, HIGH_Y = (0.12, 0.62), (-0.30, 0.32)
LOW_TOP = 0.67
LOW_X, LOW_Y = (0.06, 0.60), (-0.78, -0.31)
TABLE_SLAB = 0.03
BOX_HALF = np.array([0.17, 0.14, 0.09])  # outer half-extents
BOX_WALL = 0.012
BOX_MASS = 0.40
BOX_X, BOX_Y = 0.32, HIGH_Y[0] - 0.005 - BOX_HALF[1]  # nominal centre
BIN_R, BIN_H, BIN_WALL, BIN_SEGMENTS = 0.30, 0.60, 0.02, 12
BIN_BEARING_DEG, BIN_DIST = (240.0, 250.0), (1.9, 2.1)  # from the box's centre
RUBBISH_X, RUBBISH_Y = (0.21, 0.32), (-0.18, 0.22)
ARM_RADIUS = 0.035
# ---------------------------------------------------------------- verdict thresholds
LOST_BELOW = HIGH_TOP - 0.10
LIFT_CLEAR = 0.04
HOLD_S = 1.0
CARRY_RADIUS = BIN_R + BIN_WALL + 0.13
SETTLE_S = 0.5
FAIL_S = 0.3
# ---------------------------------------------------------------- expert
SWEEP_GAP = 0.010  # m: IK height of the forearm line over the table ...
SWEEP_TIP = 0.03  # ... and how much lower its hand end is aimed (the real arm then lies level)
SWEEP_SPEED = 0.10  # m/s side-step while sweeping
MAX_PASSES = 3  # sweeps before the expert gives up on a piece left on the table
HUG_GAP = 0.17  # m from the base to the box's near wall when hugging (the chest is at 0.083)
HUG_DEG = 30.0  # downward slope of the hugging forearms
SQUEEZE = 0.05  # m the forearm lines are commanded inside the box's walls
LIFT_SWING = 1.0  # rad of shoulder pitch that raises the hugging arms ...
LIFT_ELBOW = 0.95  # ... with this share of it added at the elbow, so the forearms stay parallel
LIFT_BACK = 0.17  # m the base steps back meanwhile (the swing carries the box ~0.13 m forward)
_ARM_LINKS = ("shoulder_yaw_link", "elbow_link", "wrist_roll_link", "wrist_pitch_link",
              "wrist_yaw_link")


def hug_pose(box_xy: tuple[float, float]) -> np.ndarray:
    """Base pose (x, y, yaw) the expert hugs the box from: its -y side, facing +y (the box's
    +y wall is flush with the high table)."""
    return np.array([box_xy[0], box_xy[1] - BOX_HALF[1] - HUG_GAP, math.pi / 2])


def carry_start_pose(box_xy: tuple[float, float]) -> np.ndarray:
    """Base pose the expert backs off to with the lifted box before it turns to the bin."""
    return hug_pose(box_xy) - np.array([0.0, 0.4, 0.0])


def turn_to_bin(params: dict[str, Any]) -> float:
    """Signed yaw (rad, left positive) the expert turns through at the carry's start."""
    start = carry_start_pose(params["box"])
    d = np.asarray(params["bin"]) - start[:2]
    turn = math.atan2(d[1], d[0]) - start[2]
    return (turn + math.pi) % (2 * math.pi) - math.pi


def _box_geoms(half: np.ndarray, wall: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """(centre, half-size) of the floor and four walls of an open box, in its frame."""
    hx, hy, hz = half
    return [(np.array([0, 0, -hz + wall / 2]), np.array([hx, hy, wall / 2])),
            (np.array([hx - wall / 2, 0, wall / 2]), np.array([wall / 2, hy, hz - wall / 2])),
            (np.array([-hx + wall / 2, 0, wall / 2]), np.array([wall / 2, hy, hz - wall / 2])),
            (np.array([0, hy - wall / 2, wall / 2]), np.array([hx - wall, wall / 2, hz - wall / 2])
             ),
            (np.array([0, -hy + wall / 2, wall / 2]), np.array([hx - wall, wall / 2, hz - wall / 2])
             )]


def _add_table(spec: mujoco.MjSpec, name: str, xs: tuple[float, float], ys: tuple[float, float],
               top: float, rgba: list[float]) -> None:
    world = spec.worldbody
    cx, cy = (xs[0] + xs[1]) / 2, (ys[0] + ys[1]) / 2
    hx, hy = (xs[1] - xs[0]) / 2, (ys[1] - ys[0]) / 2
    world.add_geom(name=f"{name}_top", type=mujoco.mjtGeom.mjGEOM_BOX,
                   pos=[cx, cy, top - TABLE_SLAB / 2], size=[hx, hy, TABLE_SLAB / 2], rgba=rgba)
    leg = (top - TABLE_SLAB) / 2
    for sx in (-1, 1):
        for sy in (-1, 1):
            world.add_geom(name=f"{name}_leg{sx:+d}{sy:+d}", type=mujoco.mjtGeom.mjGEOM_BOX,
                           pos=[cx + sx * (hx - 0.08), cy + sy * (hy - 0.08), leg],
                           size=[0.02, 0.02, leg], rgba=rgba)


# ---------------------------------------------------------------- the task
class ComposedCleanup(Task):
    name = "cleanup"
    instruction = ("Sweep the garbage from the high table into the storage box on the adjacent "
                   "lower table using your forearm. Then pick up the box by hugging it with both "
                   "arms, carry it to the black trash bin, and throw the entire box into the bin.")
    duration_s = 180.0
    execute_tokens = 8  # with decisions held 16 tokens the two-arm lift never holds the box
    stage_names = ("sweep", "lift", "carry")
    #: DART recordings only: the turn to the bin runs on past its heading in some episodes,
    #: the labels turning back (`Overturn`); the benchmark's recording. None: off.
    overturn: Overturn | None = Overturn()

    # ------------------------------------------------------------ randomisation and scene
    def sample(self, rng: np.random.Generator) -> dict[str, Any]:
        n = int(rng.integers(3, 6))
        pieces: list[dict[str, Any]] = []
        while len(pieces) < n:
            x, y = float(rng.uniform(*RUBBISH_X)), float(rng.uniform(*RUBBISH_Y))
            if any(math.hypot(x - p["x"], y - p["y"]) < 0.075 for p in pieces):
                continue
            kind = str(rng.choice(["box", "ball", "can"]))
            if kind == "box":
                size = [float(rng.uniform(0.015, 0.025)) for _ in range(2)] + [
                    float(rng.uniform(0.015, 0.022))]
            elif kind == "ball":
                size = [float(rng.uniform(0.018, 0.025))]
            else:
                size = [float(rng.uniform(0.016, 0.022)), float(rng.uniform(0.022, 0.03))]
            pieces.append({"kind": kind, "size": size, "x": x, "y": y,
                           "yaw": float(rng.uniform(-math.pi, math.pi)),
                           "mass": float(rng.uniform(0.01, 0.05))})
        bearing = math.radians(float(rng.uniform(*BIN_BEARING_DEG)))
        dist = float(rng.uniform(*BIN_DIST))
        box = (BOX_X + float(rng.uniform(-0.02, 0.02)), BOX_Y - float(rng.uniform(0.0, 0.015)))
        start = (float(rng.uniform(-0.55, -0.45)), float(rng.uniform(-0.05, 0.05)),
                 float(rng.uniform(-0.1, 0.1)))
        return {"pieces": pieces, "box": box, "start": start,
                "bin": (box[0] + dist * math.cos(bearing), box[1] + dist * math.sin(bearing))}

    def build(self, spec: mujoco.MjSpec, params: dict[str, Any]) -> None:
        _add_table(spec, "high_table", HIGH_X, HIGH_Y, HIGH_TOP, [0.55, 0.4, 0.3, 1])
        _add_table(spec, "low_table", LOW_X, LOW_Y, LOW_TOP, [0.5, 0.45, 0.35, 1])
        world = spec.worldbody
        bx, by = params["box"]
        box = world.add_body(name="storage_box", pos=[bx, by, LOW_TOP + BOX_HALF[2] + 0.001])
        box.add_freejoint(name="storage_box")
        parts = _box_geoms(BOX_HALF, BOX_WALL)
        vols = [float(np.prod(h)) for _, h in parts]
        for k, (c, h) in enumerate(parts):
            box.add_geom(name=f"storage_box_{k}", type=mujoco.mjtGeom.mjGEOM_BOX, pos=list(c),
                         size=list(h), mass=BOX_MASS * vols[k] / sum(vols),
                         rgba=[0.2, 0.45, 0.8, 1], condim=4)
        for k, p in enumerate(params["pieces"]):
            size = p["size"]
            if p["kind"] == "box":
                gtype, half_z = mujoco.mjtGeom.mjGEOM_BOX, size[2]
            elif p["kind"] == "ball":
                gtype, half_z = mujoco.mjtGeom.mjGEOM_SPHERE, size[0]
                size = [size[0], 0, 0]
            else:
                gtype, half_z = mujoco.mjtGeom.mjGEOM_CYLINDER, size[1]
                size = [size[0], size[1], 0]
            body = world.add_body(name=f"rubbish_{k}", pos=[p["x"], p["y"], HIGH_TOP + half_z],
                                  quat=[math.cos(p["yaw"] / 2), 0, 0, math.sin(p["yaw"] / 2)])
            body.add_freejoint(name=f"rubbish_{k}")
            body.add_geom(name=f"rubbish_{k}", type=gtype, size=size, mass=p["mass"],
                          rgba=[0.85, 0.8, 0.3, 1], condim=6 if p["kind"] == "ball" else 3,
                          friction=[0.8, 0.02, 0.01])  # crumpled paper hardly rolls
        cx, cy = params["bin"]
        black = [0.05, 0.05, 0.05, 1]
        world.add_geom(name="bin_floor", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                       pos=[cx, cy, 0.01], size=[BIN_R + BIN_WALL, 0.01, 0], rgba=black,
                       solref=[0.05, 1.0])  # a bin bag: a soft landing for the box
        mid = BIN_R + BIN_WALL / 2
        half_len = mid * math.tan(math.pi / BIN_SEGMENTS) + BIN_WALL / 2
        for k in range(BIN_SEGMENTS):
            a = 2 * math.pi * k / BIN_SEGMENTS
            world.add_geom(name=f"bin_wall{k}", type=mujoco.mjtGeom.mjGEOM_BOX,
                           pos=[cx + mid * math.cos(a), cy + mid * math.sin(a), BIN_H / 2],
                           size=[BIN_WALL / 2, half_len, BIN_H / 2],
                           quat=[math.cos(a / 2), 0, 0, math.sin(a / 2)], rgba=black)

    # ------------------------------------------------------------ episode state
    def reset(self, env, params, rng) -> None:
        m, d = env.model, env.data
        self.params = params
        d.qpos[env.handles.base_qpos] = params["start"]  # back from the table, arms clear
        self.box = m.body("storage_box").id
        self.pieces = [m.body(f"rubbish_{k}").id for k in range(len(params["pieces"]))]
        self._free = {b: (m.jnt_qposadr[m.body_jntadr[b]], m.jnt_dofadr[m.body_jntadr[b]])
                      for b in [self.box, *self.pieces]}
        self.arm_bodies = {side: {m.body(f"{side}_{n}").id for n in _ARM_LINKS}
                           for side in ("left", "right")}
        self.torso = env.handles.torso
        self.bin_xy = np.array(params["bin"])
        self.stages = {k: False for k in self.stage_names}
        self.stage_time: dict[str, float] = {}
        self._lift = Latch(HOLD_S)
        self._settle = Latch(SETTLE_S)
        self._lost = Latch(FAIL_S)
        self._fallen = Latch(FAIL_S)
        self.ever_lost = False
        self.success = False
        self.failure = ""
        self.max_in_box = 0
        self.max_box_lift = 0.0
        self._expert_ready = False
        self.grip = ForearmGrip(self.box, [m.body(f"{side}_elbow_link").id
                                           for side in ("left", "right")])

    # ------------------------------------------------------------ privileged geometry
    def _box_frame(self, env) -> tuple[np.ndarray, np.ndarray]:
        d = env.data
        return d.xpos[self.box].copy(), d.xmat[self.box].reshape(3, 3).copy()

    def _speed(self, env, body: int) -> float:
        return float(np.linalg.norm(env.data.qvel[self._free[body][1]: self._free[body][1] + 3]))

    def in_box(self, env, p: np.ndarray) -> bool:
        c, rot = self._box_frame(env)
        q = rot.T @ (p - c)
        inner = BOX_HALF[:2] - BOX_WALL + 0.005
        return bool(abs(q[0]) < inner[0] and abs(q[1]) < inner[1]
                    and -BOX_HALF[2] + BOX_WALL - 0.02 < q[2] < BOX_HALF[2] + 0.05)

    def in_bin(self, p: np.ndarray) -> bool:
        return bool(np.linalg.norm(p[:2] - self.bin_xy) < BIN_R and p[2] < BIN_H + 0.05)

    def _box_contacts(self, env) -> tuple[float, float, bool]:
        """Normal force of the left and right arm on the box; whether anything but the arms, the
        chest and rubbish touches it."""
        m, d = env.model, env.data
        f6 = np.zeros(6)
        left = right = 0.0
        other = False
        rubbish = set(self.pieces)
        for i, _, o in env.contacts_with(self.box):
            if o in rubbish or o == self.torso:  # a hug may press the box to the chest
                continue
            mujoco.mj_contactForce(m, d, i, f6)
            if o in self.arm_bodies["left"]:
                left += abs(f6[0])
            elif o in self.arm_bodies["right"]:
                right += abs(f6[0])
            else:
                other = True
        return left, right, other

    def _box_bottom(self, env) -> tuple[float, float]:
        """(lowest z of the box's outer corners, tilt in rad)."""
        c, rot = self._box_frame(env)
        corners = np.array([[sx, sy, -1] for sx in (-1, 1) for sy in (-1, 1)]) * BOX_HALF
        z = (corners @ rot.T + c)[:, 2].min()
        return float(z), float(math.acos(np.clip(rot[2, 2], -1, 1)))

    def _held(self, env, min_bottom: float) -> bool:
        left, right, other = self._box_contacts(env)
        bottom, tilt = self._box_bottom(env)
        return left > 0.5 and right > 0.5 and not other and bottom >= min_bottom and \
            tilt < math.radians(30)

    # ------------------------------------------------------------ grip model
    def before_physics_step(self, env) -> None:
        self.grip.apply(env)

    # ------------------------------------------------------------ verdict bookkeeping
    def after_control_step(self, env) -> None:
        left, right, _ = self._box_contacts(env)
        self.grip.update(env, left, right)
        t, d = env.time, env.data
        pos = [d.xpos[b].copy() for b in self.pieces]
        in_box = [self.in_box(env, p) for p in pos]
        in_bin = [self.in_bin(p) for p in pos]
        self.max_in_box = max(self.max_in_box, sum(in_box))
        lost_now = any(not a and not b and p[2] < LOST_BELOW
                       for a, b, p in zip(in_box, in_bin, pos, strict=True))
        if self._lost.update(lost_now, t):
            self.ever_lost = True
            self.failure = self.failure or "rubbish dropped outside the box"
        box_c = d.xpos[self.box]
        bottom, _ = self._box_bottom(env)
        self.max_box_lift = max(self.max_box_lift, bottom - LOW_TOP)
        if self._fallen.update(not self.in_bin(box_c) and bottom < LOW_TOP - 0.10, t):
            self.failure = self.failure or "box dropped outside the bin"
        if not self.stages["sweep"]:
            on_table = (bottom < LOW_TOP + 0.02
                        and np.linalg.norm(box_c[:2] - self.params["box"]) < 0.10)
            if (not self.ever_lost and on_table and all(in_box)
                    and all(self._speed(env, b) < 0.1 for b in self.pieces)):
                self._mark("sweep", t)
        elif not self.stages["lift"]:
            if self._lift.update(self._held(env, LOW_TOP + LIFT_CLEAR), t):
                self._mark("lift", t)
        elif not self.stages["carry"]:
            near = np.linalg.norm(box_c[:2] - self.bin_xy) <= CARRY_RADIUS
            if near and not self.ever_lost and self._held(env, 0.3):
                self._mark("carry", t)
        still = all(self._speed(env, b) < 0.05 for b in [self.box, *self.pieces])
        settled = self.stages["carry"] and self.in_bin(box_c) and all(in_bin) and still
        if self._settle.update(settled, t):
            self.success = True

    def _mark(self, stage: str, t: float) -> None:
        self.stages[stage] = True
        self.stage_time[stage] = t

    def done(self, env) -> bool:
        return self.success or bool(self.failure)

    def evaluate(self, env) -> TaskResult:
        metrics = {"pieces": float(len(self.pieces)), "max_in_box": float(self.max_in_box),
                   "max_box_lift_m": float(self.max_box_lift),
                   "box_to_bin_m": float(np.linalg.norm(env.data.xpos[self.box][:2]
                                                        - self.bin_xy)),
                   "time_s": float(env.time)}
        for k, v in self.stage_time.items():
            metrics[f"t_{k}_s"] = float(v)
        stages = dict(self.stages)
        if self.success:
            return TaskResult(True, stages, "ok", metrics)
        if self.failure:
            reason = self.failure
        elif not stages["sweep"]:
            reason = (f"sweep: {self.max_in_box} of {len(self.pieces)} pieces in the box "
                      "at best")
        elif not stages["lift"]:
            reason = "lift: the box was never held off the table by both arms for 1 s"
        elif not stages["carry"]:
            reason = "carry: the held box never reached the bin"
        else:
            reason = "deposit: the box and its contents did not end up inside the bin"
        return TaskResult(False, stages, reason, metrics)

    # ------------------------------------------------------------ expert
    def expert(self, env) -> np.ndarray:
        if not self._expert_ready:
            self._plan(env)
        return self._expert_step(env)

    def _plan(self, env) -> None:
        """Arm poses for every phase (base frame), from IK once per episode."""
        ik = ArmIK(env.model)
        self._expert_ready = True
        ys = [p["y"] for p in self.params["pieces"]]
        bx, by = self.params["box"]
        z_sweep = HIGH_TOP + ARM_RADIUS + SWEEP_GAP
        fy = 0.17  # forearm line's lateral offset from the base during the sweep
        self.sweep_y0 = max(ys) + 0.07 - fy
        self.sweep_y1 = by - 0.01 - fy
        # hug from the box's -y side, the forearms on its +-x walls
        self.hug_base = hug_pose((bx, by))
        self.back_base = carry_start_pose((bx, by))
        wing = np.array([-0.3, -1.4, 0.0, -0.5, 0.0, 0.0, 0.0])  # right arm out, above it all
        reach = ik.reach
        sweep_hi = ik.solve("left", [0.14, fy, z_sweep + 0.08],
                            [0.14 + reach, fy, z_sweep + 0.08])
        # the tracked arm sits ~1 cm below the IK pose and its hand end rises ~1 cm: aim the
        # line a little high and tipped down so the real forearm lies level on the table
        sweep_lo = ik.solve("left", [0.135, fy, z_sweep], [0.135 + reach, fy, z_sweep - SWEEP_TIP],
                            seed=sweep_hi)
        # hug: forearm lines along the box's side walls, sloping HUG_DEG down from the elbow
        side = BOX_HALF[0] + ARM_RADIUS
        poses = {}
        for name, dy_e, dy_t, dz in (("open_hi", 0.10, 0.10, 0.08), ("open", 0.08, 0.08, 0.0),
                                     ("close", -SQUEEZE, -SQUEEZE, 0.0)):
            arms = []
            for sgn, s in ((1, "left"), (-1, "right")):
                elbow = np.array([0.05, sgn * (side + dy_e), 0.886 + dz])
                a = math.radians(HUG_DEG)
                tip = elbow + reach * np.array([math.cos(a), 0.0, -math.sin(a)])
                tip[1] = sgn * (side + dy_t)
                arms.append(ik.solve(s, elbow, tip))
            poses[name] = arms
        # lift: swing the squeezing arms forward-up about the shoulder-pitch axis (keeps the
        # squeeze), bending the elbows by nearly as much so the forearms keep their slope
        raise_ = np.array([-LIFT_SWING, 0.0, 0.0, LIFT_ELBOW * LIFT_SWING, 0.0, 0.0, 0.0])
        poses["lift"] = [poses["close"][0] + raise_, poses["close"][1] + raise_]
        self.poses = {"sweep_hi": (sweep_hi, wing),
                      "sweep_lo": (sweep_lo, wing), **{k: tuple(v) for k, v in poses.items()}}
        self.phase = "approach"
        self.overturn_plan: tuple[float, float, float] | None = None  # drawn at the walk
        self.passes = 1
        self.fy = fy
        self.phase_t = env.time
        self.arm_cmd = np.zeros(14)
        self.vel_cmd = np.zeros(3)

    def dart_push_setting(self) -> dict[str, Any] | None:
        return None if self.overturn is None else {"overturn": self.overturn.as_json()}

    def dart_push(self, env, command: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        if self.overturn is None or self.phase != "walk":
            return command
        if self.overturn_plan is None:  # the walk's first step: this episode's overturn
            self.overturn_plan = self.overturn.draw(env.time, turn_to_bin(self.params), rng)
        start, end, rate = self.overturn_plan
        if not start <= env.time < end:
            return command
        pushed = np.array(command, float)
        pushed[2] = rate / BASE_SCALE[2]
        return pushed

    def _goto(self, env, target: np.ndarray, vmax=(0.3, 0.2, 0.6), gain: float = 1.5
              ) -> float:
        """Base velocity (body frame) towards a world pose; returns the remaining distance."""
        pose = env.base_pose()
        err = np.asarray(target, float) - pose
        err[2] = (err[2] + math.pi) % (2 * math.pi) - math.pi
        c, s = math.cos(pose[2]), math.sin(pose[2])
        body = np.array([c * err[0] + s * err[1], -s * err[0] + c * err[1], err[2]])
        want = np.clip(gain * body, -np.asarray(vmax), np.asarray(vmax))
        self.vel_cmd += np.clip(want - self.vel_cmd, -0.015, 0.015)  # ~0.75 m/s^2
        return float(max(np.linalg.norm(err[:2]), abs(err[2]) * 0.3))

    def _arms_to(self, pose: str, rate: float = 0.025) -> bool:
        target = np.concatenate(self.poses[pose])
        step = np.clip(target - self.arm_cmd, -rate, rate)
        self.arm_cmd += step
        return bool(np.abs(target - self.arm_cmd).max() < 1e-6)

    def _next(self, env, phase: str) -> None:
        self.phase, self.phase_t = phase, env.time

    def _expert_step(self, env) -> np.ndarray:
        t = env.time - self.phase_t
        ph = self.phase
        pose = env.base_pose()
        if ph == "approach":  # raise the arm first (the hands start below the table top)
            if self._arms_to("sweep_hi"):
                dist = self._goto(env, [0.0, self.sweep_y0, 0.0])
                if dist < 0.01:
                    self._next(env, "lower")
            else:
                self._goto(env, pose)
        elif ph == "lower":
            self._goto(env, [0.0, self.sweep_y0, 0.0])
            if self._arms_to("sweep_lo", 0.01) and t > 1.0:
                self._next(env, "sweep")
        elif ph == "sweep":
            self._arms_to("sweep_lo")
            dist = self._goto(env, [0.0, self.sweep_y1, 0.0], vmax=(0.1, SWEEP_SPEED, 0.3))
            if dist < 0.01:
                self._next(env, "dwell")
        elif ph == "dwell":
            self._goto(env, [0.0, self.sweep_y1, 0.0])
            if t > 0.8 and self._arms_to("sweep_hi", 0.015):
                left = self._left_on_table(env)
                if left and self.passes < MAX_PASSES:  # a piece slipped under: sweep again
                    self.passes += 1
                    self.sweep_y0 = max(left) + 0.07 - self.fy
                    self._next(env, "approach")
                else:
                    self._next(env, "step_back")
        elif ph == "step_back":  # clear of the box before turning
            self.route = [np.array([-0.12, self.sweep_y1, 0.0]),
                          np.array([-0.12, self.sweep_y1, math.pi / 2]),
                          np.array([-0.12, self.hug_base[1] - 0.12, math.pi / 2]),
                          self.hug_base - np.array([0.0, 0.12, 0.0]), self.hug_base]
            self._next(env, "reposition")
        elif ph == "reposition":
            self._arms_to("sweep_hi")
            if self._goto(env, self.route[0], vmax=(0.15, 0.15, 0.5)) < 0.01:
                self.route.pop(0)
                if not self.route:
                    self._next(env, "open")
        elif ph == "open":
            self._goto(env, self.hug_base)
            if self._arms_to("open_hi", 0.02):
                self._next(env, "descend")
        elif ph == "descend":
            self._goto(env, self.hug_base)
            if self._arms_to("open", 0.015) and t > 0.5:
                self._next(env, "squeeze")
        elif ph == "squeeze":
            self._goto(env, self.hug_base)
            done = self._arms_to("close", 0.006)
            left, right, _ = self._box_contacts(env)
            if done and t > 1.0 and left > 4 and right > 4:
                self._next(env, "lift")
        elif ph == "lift":  # the swing also carries the box forward: step back as much
            done = self._arms_to("lift", 0.006)
            i = JOINT_NAMES.index("left_shoulder_pitch_joint") - 15
            c0, c1 = self.poses["close"][0][0], self.poses["lift"][0][0]
            progress = float(np.clip((self.arm_cmd[i] - c0) / (c1 - c0), 0, 1))
            back = self.hug_base - np.array([0.0, LIFT_BACK * progress, 0.0])
            self._goto(env, back, vmax=(0.1, 0.05, 0.1), gain=4.0)
            if done and t > 3.0:
                self.carry_offset = self._box_in_base(env)
                self._next(env, "back")
        elif ph == "back":
            dist = self._goto(env, self.back_base, vmax=(0.2, 0.1, 0.3))
            if dist < 0.02:
                self._next(env, "turn")
        elif ph == "turn":
            d = self.bin_xy - pose[:2]
            heading = math.atan2(d[1], d[0])
            self.walk_target = np.array([*(self.bin_xy - self.carry_offset[0] * np.array(
                [math.cos(heading), math.sin(heading)])), heading])
            if self._goto(env, [pose[0], pose[1], heading], vmax=(0.1, 0.1, 0.5)) < 0.01:
                self._next(env, "walk")
        elif ph == "walk":
            if self._goto(env, self.walk_target, vmax=(0.35, 0.15, 0.4)) < 0.03:
                self._next(env, "align")
        elif ph == "align":
            err = self.bin_xy - env.data.xpos[self.box][:2]
            target = np.array([pose[0] + err[0], pose[1] + err[1], self.walk_target[2]])
            self._goto(env, target, vmax=(0.1, 0.1, 0.2), gain=1.0)
            if np.linalg.norm(err) < 0.04 and t > 0.5:
                self._next(env, "drop")
        elif ph == "drop":
            self._goto(env, [pose[0], pose[1], self.walk_target[2]])
            if self._arms_to("open_hi", 0.05) and t > 1.0:
                self._next(env, "rest")
        else:
            self._goto(env, pose)
        return encode_command(base_velocity=tuple(self.vel_cmd), left_arm=self.arm_cmd[:7],
                              right_arm=self.arm_cmd[7:])

    def _left_on_table(self, env) -> list[float]:
        """y of the pieces still on the high table (privileged)."""
        out = []
        for b in self.pieces:
            p = env.data.xpos[b]
            if p[2] > HIGH_TOP and HIGH_X[0] < p[0] < HIGH_X[1] and HIGH_Y[0] < p[1] < HIGH_Y[1]:
                out.append(float(p[1]))
        return out

    def _box_in_base(self, env) -> np.ndarray:
        pose = env.base_pose()
        d = env.data.xpos[self.box][:2] - pose[:2]
        c, s = math.cos(pose[2]), math.sin(pose[2])
        return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
