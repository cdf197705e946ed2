"""Table Sweeping: sweep five objects across a blue divider with the forearm.

Scene. A table (a 3 cm top, 0.55 m deep, 1.6 m wide, visual-only legs) stands in front of the
robot, its near edge 0.34-0.42 m ahead of the pelvis. The top height is 0.90 m +- 0.12 m
(uniform); the paper's +-15 cm is cut to +-12 cm because the sim's pelvis is fixed at 0.76 m
(no squat, no tiptoe) and outside this band the G1 cannot lay its forearm flat on the table.
A blue divider (a visual-only strip, 1.6 cm wide) runs along the robot's x axis at world y = 0
over the whole depth of the table. Five free objects start on the robot's left (+y) of it, in
two rows (8.5 cm and 24 cm behind the edge), 3 in one row and 2 in the other; the assignment,
order, gaps, yaw and a +-1 cm row jitter are random: a gear (a 30 g disc with eight teeth), a
cup (a 100 g cylinder, 9 cm tall), an IC card (5 g, 2 mm thick), a cardboard card (4 g, 3 mm
thick) and a duck (a 50 g compound: flat disc base, ellipsoid body, sphere head, box beak).
The cards are thicker than real ones (0.8 / ~1.5 mm) so the contact solver holds them.
The robot wears a sweeping cuff over its left wrist (part of this task's setup, added to the
robot's spec in `build`): two colliding capsules of the sleeve's radius (3.5 cm) on the wrist
capsule's axis, one on the wrist-pitch link from the forearm capsule's distal end to the
wrist-yaw joint, one on the wrist-yaw link from that joint to the hand capsule. Without it the
forearm, wrist and hand capsules leave axial gaps of 2.8 and 5.6 cm whose necks (3 mm and
1.4 cm above the capsules' bottom line) swallow a card or let it be ridden over.
Friction is set by geom priority: the cards' 0.2 governs their contacts with the table and each
other, then the table's 0.35 everything else on it (objects and sleeves slide on a laminate
top), then the other objects' 0.7 their contacts with the sleeves and each other. Explicit
contact pairs give the gear, cup and duck the objects' 0.7 against every arm capsule and the
cuff, and give card-on-arm contacts the robot's own friction (1.0, MuJoCo's default, which
the cards' priority would otherwise override) and stiff contacts (solref 5 ms, solimp up to
0.999) for everything a card touches: a 4-5 g card squeezed between an arm and the top is
otherwise squashed into it and creeps out from under the arm. The robot starts at
y ~ U(-0.05, 0.05).

Script. Nothing moves but the robot: the objects are passive.

Expert (privileged: table height and edge, object poses, true contact forces and the true
pose of the loaded arm). It tucks the right arm back, brings the left hand up in front of the
chest (joint-space waypoints that stay behind the table edge), raises the forearm to a ready
pose, sidesteps left until the forearm is 6 cm left of every object still to cross, walks in
until the table edge is 21.5 cm ahead of the pelvis (the elbow hangs off the edge; the near row
then lies under the forearm tip and the wrist, the far row under the hand), lowers the arm and
sidesteps right at 0.12 m/s. While pressed, two integral loops run on the true state: the
arm's total vertical force on the table and on the cards is held at 6 N along the IK's
lowering direction, and the measured axis ends of the forearm, wrist and hand capsules (which
sag at the waist and shoulder under load) are driven level and parallel to x through the IK's
Jacobian; the sweep starts only once they are level within 1 mm. A pass ends when every object
lies 3 cm past the divider, when everything left has been ridden over, or when the forearm
reaches y = -0.5 m; then the arm lifts to the ready pose and, if objects remain, the robot backs
off (edge 0.36 m ahead), realigns left of what remains and sweeps again (at most 4 passes).
The first pass is swept with the base yawed 0.1 rad (left turn: the forearm's proximal end
leads), so a row of pushed objects, which squeeze each other sideways along the arm, drifts
away from the near edge rather than off it; later passes are straight, and the robot walks in
up to 8 cm further so the farthest object still to cross lies 6 cm inside the hand's end (and
none behind the forearm's proximal end).
The press pose comes from a damped least-squares IK at reset (waist roll/pitch + the seven
left-arm joints) that lays the forearm, wrist and hand capsules level and parallel to x at the
table height. The sleeve feels the press only where the forearm bears it: the cuff on the wrist
links carries no skin, and the upper arm's contact on the table's edge lands below its taxels.
Measured over the expert's episodes (seeds 0-4, `univlat sim touch --task
sweeping --with table obj_ic_card obj_cardboard_card`): the skin is lit in 25 % of the steps
that press the table or a card, and the cuff alone bears the press in 59 %, so the skin does not
show most of the 6 N loop a policy must learn.

Success (paper: all five objects cross the blue divider without falling off the table; large
unsafe interactions with the table fail; 60 s timeout). Measured here:
- crossed: at the end, every object lies wholly beyond the divider's far edge (the world
  bounding box of each of its geoms has max y < -0.008 m) and is on the table top (centre above
  the top minus 2 cm, inside the top's footprint);
- no fall: no object's centre ever drops 5 cm below the table top (ends the episode at once);
- safe: the normal force between the robot and the table, averaged over 0.1 s (5 control
  steps), never exceeds 80 N (our reading of "large unsafe interactions": about four times the
  expert's, which peaks near 20 N; ends the episode at once).
The episode ends early once every object has crossed and all are still (< 2 cm/s) and untouched
by the robot for 0.5 s. Stages: a forearm touched the table, then one per object that ends
wholly across.

Known weakness. Measured (seeds 0-39, `_expert_until_lifted` in the tests): 34 of 40 (85 %); 19
of 0-19, 15 of 20-39; seeds 0-9: 10 of 10. Before the first-pass yaw and the walk-in it was 11
of 0-19 (about 55 %; 5 of 12 before the cuff). What is left: an object squeezed off the near
edge in the first pass (seeds 14, 21, 30, 33) and objects still short of the divider after four
passes (27, 34). The outcome is chaotic: small changes reshuffle which seeds win. History,
measured with straight passes, at most 3, and no walk-in: the pressed arm stick-slips sideways
on the top (its line swings by about +-0.02 rad) and a pushed cup, gear or duck spins and drifts
along the arm toward the robot until it falls off the near edge; far objects pushed out past the
hand were left behind. Tried then and not kept (each measured on seeds 0-11 unless said): yawing
the base 0.1 / 0.2 rad so the arm's proximal end leads (no falls, but far-row objects are pushed
out past the hand's reach: 2 and 0 of 12); a V-shaped arm (base yaw 0.1 rad, hand yawed back 0.2
rad; 3 of 12); ending a pass when an object nears the near edge and sweeping on with the base
yawed (7 of 12); 0.3 object-arm friction (4 of 12); 0.08 m/s (8 of 14); a fourth pass (8 of 14).
Then, each on seeds 0-13 (baseline 8) or 0-19 (baseline 11): torsional friction on the objects'
table contacts (table condim 4, 1 cm: 7 of 14); rolling friction on the object-arm pairs (condim
6, 2 mm: 7 of 14); both (4 of 20); 0.25 friction between objects (5 of 14); explicit
sleeve-table pairs at 0.15 (5 of 14); base yaw 0.04 rad on every pass (5 of 14), on the first
pass only (4 of 14), on the later passes only (7 of 14); 4 mm cards (10 of 20); 0.16 m/s (9 of
20). None moves the rate beyond seed-to-seed noise; seeds 8 and 17 lose the cup in the first
pass under every variant. Traced (seed 8): the cup there never touches the arm; the gear, pushed
by the forearm, slides round to the cup's far side (their contact normal turns from +y to +x
over 1.5 s), so the cup is squeezed toward the near edge and the table's 0.35 friction cannot
hold it: a row of round objects pushed by a straight line is unstable, whatever the contact
model.
See tests/test_sim_sweeping.py.
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

from univlat.sim.decoder import encode_command
from univlat.sim.robot import JOINT_NAMES, RobotHandles, nominal_pose
from univlat.sim.tasks.base import Task, TaskResult

TABLE_DEPTH = 0.55  # m, along x
TABLE_HALF_WIDTH = 0.80  # m, along y
TABLE_THICK = 0.03
TABLE_FRICTION = 0.35
# MuJoCo's default contact softness (dominant via solmix): the base reference now ramps per
# physics step, so the pressed forearm no longer needs a soft, damped top to stop chattering
TABLE_SOLREF = (0.02, 1.0)
OBJECT_FRICTION = 0.7
CARD_THICK = {"ic_card": 0.002, "cardboard_card": 0.003}  # m
CARD_FRICTION = 0.2  # smooth plastic / coated card on the laminate top (and card on card)
# a light card between arm and table is held by stiff contacts, or it is squeezed flat
CARD_SOLREF = (0.005, 1.0)
CARD_SOLIMP = (0.99, 0.999, 0.001, 0.5, 2.0)
SLEEVE_CARD_FRICTION = 1.0  # the robot's own friction (MuJoCo's default), on a card
SLEEVE_OBJECT_FRICTION = OBJECT_FRICTION  # explicit pairs: the arm's grip on the rigid objects
# a sweeping cuff over the left wrist, on the wrist capsule's axis: wrist-pitch frame, from the
# forearm capsule's distal end (elbow frame x 0.10) to the wrist-yaw joint; wrist-yaw frame,
# from that joint to the hand capsule's proximal end (x 0.07)
CUFF = {"left_sweep_cuff": ("left_wrist_pitch_link", (-0.038, -0.0019, 0.0, 0.046, 0.0, 0.0)),
        "left_sweep_cuff_hand": ("left_wrist_yaw_link", (0.0, 0.0, 0.0, 0.07, 0.0, 0.0))}
_ARM_GEOMS = (*(f"{side}_{g}_collision" for side in ("left", "right")
                for g in ("shoulder_yaw", "elbow_yaw", "wrist", "hand")), *CUFF)
DIVIDER_HALF_WIDTH = 0.008
HEIGHT_RANGE = (0.78, 1.02)  # m: 0.90 +- 0.12
START_EDGE_RANGE = (0.34, 0.42)  # m: table edge ahead of the pelvis at the start
WORK_EDGE = 0.215  # m: table edge ahead of the pelvis while sweeping (expert): the elbow
# hangs just off the edge so the forearm, not the upper arm, bears on the table
PUSHER_X = 0.14  # m: proximal end of the forearm capsule axis ahead of the pelvis
ROW_OFFSETS = (0.085, 0.24)  # m behind the table edge: near row, far row
ROW_SPAN = (0.06, 0.50)  # m: objects start with y in this band (left of the divider)
FALL_DROP = 0.05  # m below the table top: an object has fallen
UNSAFE_FORCE_N = 80.0
UNSAFE_WINDOW = 5  # control steps (0.1 s)
PRESS_FORCE_N = 6.0  # forearm (and elbow) on the table
LEVEL_GAIN = 0.15  # share of the measured levelling error corrected per control step
LEVEL_LIMIT = 0.3  # rad: most the leveller may add to any joint of the press pose
SWEEP_SPEED = 0.12  # m/s
SWEEP_END_Y = -0.5  # m: a pass ends when the forearm reaches this world y ...
CROSS_MARGIN = 0.03  # m: ... or every object is this far past the divider's far edge
MAX_PASSES = 4
REACH_SHIFT_MAX = 0.08  # m: on a later pass the robot walks in up to this much further, so
# objects pushed out toward the far side of the table lie under the hand, not beyond it
SWEEP_YAW = (0.1, 0.0)  # rad, per pass (the last repeats): base yaw; > 0: the proximal end leads
HAND_MARGIN = 0.06  # m: the farthest object's centre stays this far inside the hand's end
RETREAT_EDGE = 0.36  # m: table edge ahead of the pelvis between passes (arm off the table)
READY_LIFT = 0.04  # m: the ready pose's forearm height above the press pose
READY_FLEX = 1.1  # rad of extra elbow flexion in the ready pose (hand up)
CAPSULE_R = 0.035
UPPER_ARM_CLEAR = 0.0  # m: the upper arm's elbow end stays this far above the forearm axis
SETTLE_S = 0.5
OBJECT_NAMES = ("gear", "cup", "ic_card", "cardboard_card", "duck")
# circumscribed horizontal radius of each object about its origin, for non-overlapping rows
FOOTPRINT = {"gear": 0.044, "cup": 0.04, "ic_card": 0.051, "cardboard_card": 0.055,
             "duck": 0.062}
_LEFT_ARM = [JOINT_NAMES.index(f"left_{j}_joint") for j in (
    "shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow", "wrist_roll", "wrist_pitch",
    "wrist_yaw")]
_IK_JOINTS = [JOINT_NAMES.index("waist_roll_joint"), JOINT_NAMES.index("waist_pitch_joint"),
              *_LEFT_ARM]
_IK_LO = np.array([-0.2, -0.3, -1.5, -0.05, *[-1.5] * 5])  # no adduction into the torso
_IK_HI = np.array([0.2, 0.4, *[1.5] * 7])
_PUSHER = ("left_elbow_yaw_collision", "left_wrist_collision", "left_hand_collision",
           "left_shoulder_yaw_collision")  # the last: the upper arm, kept off the table
_FORE_BODIES = ("left_shoulder_yaw_link", "left_elbow_link")
_HAND_BODIES = ("left_wrist_roll_link", "left_wrist_pitch_link", "left_wrist_yaw_link")
RIGHT_TUCK = (0.45, -0.1, 0.0, -0.3, 0.0, 0.0, 0.0)  # right arm back, away from the table edge
# joint-space waypoints that bring the left hand up in front of the chest, behind the table edge
_LIFT_BACK = np.array([0.0, 0.0, 0.3, 0.1, 0.0, -1.4, 0.0, 0.0, 0.0])
_FOLD = np.array([0.0, 0.0, -0.6, 0.1, 0.0, -1.4, 0.0, 0.0, 0.0])


def _add_object(world: mujoco.MjsBody, name: str, pos: list[float], yaw: float) -> None:
    """One free object, its origin at the centre of its base."""
    g = mujoco.mjtGeom
    quat = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
    body = world.add_body(name=f"obj_{name}", pos=pos, quat=quat)
    body.add_freejoint(name=f"obj_{name}")

    kw = {"friction": [OBJECT_FRICTION, 0.005, 0.0001], "priority": 1, "condim": 3}
    card = {"friction": [CARD_FRICTION, 0.005, 0.0001], "priority": 3, "condim": 3,
            "solref": list(CARD_SOLREF), "solimp": list(CARD_SOLIMP)}
    if name == "gear":
        body.add_geom(type=g.mjGEOM_CYLINDER, size=[0.035, 0.008, 0], pos=[0, 0, 0.008],
                      mass=0.022, rgba=[0.75, 0.75, 0.78, 1], **kw)
        for k in range(8):
            a = 2 * np.pi * k / 8
            body.add_geom(type=g.mjGEOM_BOX, size=[0.005, 0.005, 0.008],
                          pos=[0.039 * np.cos(a), 0.039 * np.sin(a), 0.008],
                          quat=[np.cos(a / 2), 0, 0, np.sin(a / 2)], mass=0.001,
                          rgba=[0.75, 0.75, 0.78, 1], **kw)
    elif name == "cup":
        body.add_geom(type=g.mjGEOM_CYLINDER, size=[0.04, 0.045, 0], pos=[0, 0, 0.045],
                      mass=0.10, rgba=[0.95, 0.95, 0.9, 1], **kw)
    elif name == "ic_card":
        t = CARD_THICK["ic_card"] / 2
        body.add_geom(name="ic_card_geom", type=g.mjGEOM_BOX, size=[0.0428, 0.027, t],
                      pos=[0, 0, t],
                      mass=0.005, rgba=[0.9, 0.8, 0.2, 1], **card)
    elif name == "cardboard_card":
        body.add_geom(name="cardboard_card_geom", type=g.mjGEOM_BOX,
                      size=[0.045, 0.032, CARD_THICK["cardboard_card"] / 2],
                      pos=[0, 0, CARD_THICK["cardboard_card"] / 2],
                      mass=0.004, rgba=[0.7, 0.55, 0.35, 1], **card)
    elif name == "duck":
        yellow = [1.0, 0.85, 0.1, 1]
        body.add_geom(type=g.mjGEOM_CYLINDER, size=[0.028, 0.004, 0], pos=[0, 0, 0.004],
                      mass=0.01, rgba=yellow, **kw)  # flat base: an ellipsoid alone rocks
        body.add_geom(type=g.mjGEOM_ELLIPSOID, size=[0.04, 0.03, 0.025], pos=[0, 0, 0.029],
                      mass=0.028, rgba=yellow, **kw)
        body.add_geom(type=g.mjGEOM_SPHERE, size=[0.018, 0, 0], pos=[0.028, 0, 0.062],
                      mass=0.01, rgba=yellow, **kw)
        body.add_geom(type=g.mjGEOM_BOX, size=[0.01, 0.007, 0.004], pos=[0.052, 0, 0.060],
                      mass=0.002, rgba=[1.0, 0.5, 0.1, 1], **kw)
    else:  # pragma: no cover - OBJECT_NAMES is closed
        raise KeyError(name)


class _PusherIK:
    """Arm poses that lay the left forearm, wrist and hand level along x at a given height.

    Damped Gauss-Newton on finite differences, in the robot's own frame (base at the origin),
    on a scratch copy of the state: the compiled model is the episode's, so the poses follow any
    change to the robot's geometry."""

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        self.data = mujoco.MjData(model)
        self.handles = RobotHandles.resolve(model)
        self.q0 = nominal_pose()
        self.geoms = [model.geom(n).id for n in _PUSHER]

    def _points(self, x: np.ndarray) -> list[np.ndarray]:
        m, d = self.model, self.data
        q = self.q0.copy()
        q[_IK_JOINTS] += x
        d.qpos[:] = 0
        d.qpos[self.handles.qpos] = q
        mujoco.mj_kinematics(m, d)
        pts = []
        for g in self.geoms:  # capsule axis ends: distal first (the capsule's -z end)
            axis = d.geom_xmat[g].reshape(3, 3)[:, 2] * m.geom_size[g, 1]
            pts += [d.geom_xpos[g] - axis, d.geom_xpos[g] + axis]
        return pts

    def _residual(self, x: np.ndarray, zc: float, xe: float) -> np.ndarray:
        fa, fb, wa, wb, ha, hb, _, ua = self._points(x)
        zh = zc
        r = [fa[2] - zc, fb[2] - zc, wa[2] - zh, wb[2] - zh, 0.5 * (ha[2] - zh),
             0.5 * (hb[2] - zh), fa[1] - fb[1], wa[1] - fb[1], wb[1] - fb[1],
             0.5 * (hb[1] - fb[1]), 0.3 * (fb[0] - xe), min(0.0, ua[2] - zc - UPPER_ARM_CLEAR)]
        return np.concatenate([r, 0.003 * x])

    def solve(self, zc: float, xe: float, starts: list[np.ndarray],
              iters: int = 30) -> tuple[np.ndarray, float]:
        """(offsets of waist roll, waist pitch, 7 left-arm joints; worst residual in m)."""
        best, best_err = None, np.inf
        for x0 in starts:
            x = np.clip(np.array(x0, float), _IK_LO, _IK_HI)
            for _ in range(iters):
                r = self._residual(x, zc, xe)
                jac = np.empty((len(r), len(x)))
                for i in range(len(x)):
                    dx = x.copy()
                    dx[i] += 1e-5
                    jac[:, i] = (self._residual(dx, zc, xe) - r) / 1e-5
                step = np.linalg.solve(jac.T @ jac + 1e-3 * np.eye(len(x)), -jac.T @ r)
                x = np.clip(x + step, _IK_LO, _IK_HI)
            err = float(np.abs(self._residual(x, zc, xe)[:12]).max())
            if err < best_err:
                best, best_err = x, err
            if best_err < 0.003:
                break
        return best, best_err

    def level_jacobian(self, x: np.ndarray, xe: float) -> np.ndarray:
        """d level_error / d x at pose `x` (finite differences)."""
        e0 = level_error(self._points(x), xe)
        jac = np.empty((len(e0), len(x)))
        for i in range(len(x)):
            dx = x.copy()
            dx[i] += 1e-5
            jac[:, i] = (level_error(self._points(dx), xe) - e0) / 1e-5
        return jac

    def forearm_y(self, x: np.ndarray) -> float:
        """y of the forearm axis (robot frame) in pose `x`."""
        return float(self._points(x)[1][1])


def level_error(pts: list[np.ndarray], xe: float) -> np.ndarray:
    """How far the forearm-wrist-hand chain is from lying level and parallel to x (each axis
    end's height minus their mean, the sideways offsets, the elbow end's x), then that mean
    height last."""
    fa, fb, wa, wb, ha, hb = pts[:6]
    z = np.array([fa[2], fb[2], wa[2], wb[2], ha[2], hb[2]])
    zm = float(z.mean())
    return np.array([*(z - zm), fa[1] - fb[1], wa[1] - fb[1], wb[1] - fb[1],
                     0.5 * (hb[1] - fb[1]), 0.3 * (fb[0] - xe), zm])


def _smooth(s: float) -> float:
    s = min(max(s, 0.0), 1.0)
    return s * s * (3 - 2 * s)



def _place_row(rng: np.random.Generator, names: list[str]) -> list[float]:
    """y centres (left to right, i.e. decreasing) of `names` in ROW_SPAN, random gaps."""
    gap_min = 0.015
    radii = [FOOTPRINT[n] for n in names]
    slack = ROW_SPAN[1] - ROW_SPAN[0] - 2 * sum(radii) - gap_min * (len(names) - 1)
    gaps = rng.dirichlet(np.ones(len(names) + 1)) * max(slack, 0.0)
    ys, y = [], ROW_SPAN[1]
    for k, r in enumerate(radii):
        y -= gaps[k] + r
        ys.append(y)
        y -= r + gap_min
    return ys


class TableSweeping(Task):
    name = "sweeping"
    instruction = ("Use your forearm to sweep all objects across the blue divider from one "
                   "side of the table to the other.")
    duration_s = 60.0
    stage_names = ("forearm_on_table", *(f"crossed_{n}" for n in OBJECT_NAMES))

    # ------------------------------------------------------------------ scene
    def sample(self, rng: np.random.Generator) -> dict[str, Any]:
        height = float(rng.uniform(*HEIGHT_RANGE))
        edge = float(rng.uniform(*START_EDGE_RANGE))
        order = [str(n) for n in rng.permutation(OBJECT_NAMES)]
        n_near = int(rng.integers(2, 4))
        objects: dict[str, list[float]] = {}
        for row, names in enumerate((order[:n_near], order[n_near:])):
            x_row = edge + ROW_OFFSETS[row]
            for name, y in zip(names, _place_row(rng, names), strict=True):
                objects[name] = [round(x_row + float(rng.uniform(-0.01, 0.01)), 4),
                                 round(y, 4), round(float(rng.uniform(-np.pi, np.pi)), 4)]
        return {"table_height": round(height, 4), "table_edge": round(edge, 4),
                "robot_y": round(float(rng.uniform(-0.05, 0.05)), 4), "objects": objects}

    def build(self, spec: mujoco.MjSpec, params: dict[str, Any]) -> None:
        g = mujoco.mjtGeom
        h, edge = params["table_height"], params["table_edge"]
        for cuff, (body, fromto) in CUFF.items():
            spec.body(body).add_geom(
                name=cuff, type=g.mjGEOM_CAPSULE, size=[CAPSULE_R, 0, 0], fromto=list(fromto),
                group=3, rgba=[0.2, 0.3, 0.8, 0.5], solref=[0.01, 1.0], density=0.0)
        xc = edge + TABLE_DEPTH / 2
        table = spec.worldbody.add_body(name="table", pos=[xc, 0, h - TABLE_THICK / 2])
        table.add_geom(name="table_top", type=g.mjGEOM_BOX,
                       size=[TABLE_DEPTH / 2, TABLE_HALF_WIDTH, TABLE_THICK / 2],
                       friction=[TABLE_FRICTION, 0.005, 0.0001], priority=2, condim=3,
                       solref=TABLE_SOLREF, solmix=50.0, rgba=[0.82, 0.74, 0.62, 1])
        leg_h = (h - TABLE_THICK) / 2
        for sx in (-1, 1):
            for sy in (-1, 1):
                table.add_geom(type=g.mjGEOM_BOX, size=[0.02, 0.02, leg_h],
                               pos=[sx * (TABLE_DEPTH / 2 - 0.04),
                                    sy * (TABLE_HALF_WIDTH - 0.04),
                                    -TABLE_THICK / 2 - leg_h],
                               contype=0, conaffinity=0, rgba=[0.5, 0.4, 0.3, 1])
        table.add_geom(name="divider", type=g.mjGEOM_BOX,
                       size=[TABLE_DEPTH / 2, DIVIDER_HALF_WIDTH, 0.0005],
                       pos=[0, 0, TABLE_THICK / 2 + 0.0005], contype=0, conaffinity=0,
                       rgba=[0.1, 0.3, 0.95, 1])
        for name in OBJECT_NAMES:
            x, y, yaw = params["objects"][name]
            _add_object(spec.worldbody, name, [x, y, h + 0.0003], yaw)
        for name in ("gear", "cup", "duck"):  # explicit pairs replace the dynamic ones
            for k, geom in enumerate(spec.body(f"obj_{name}").geoms):
                geom.name = f"obj_{name}_{k}"
                for arm in _ARM_GEOMS:
                    spec.add_pair(geomname1=geom.name, geomname2=arm, condim=3,
                                  friction=[SLEEVE_OBJECT_FRICTION] * 2
                                  + [0.005, 0.0001, 0.0001])
        for card in ("ic_card", "cardboard_card"):
            for arm in _ARM_GEOMS:
                spec.add_pair(geomname1=f"{card}_geom", geomname2=arm, condim=3,
                              friction=[SLEEVE_CARD_FRICTION] * 2 + [0.005, 0.0001, 0.0001],
                              solref=list(CARD_SOLREF), solimp=list(CARD_SOLIMP))

    # ------------------------------------------------------------------ episode state
    def reset(self, env, params: dict[str, Any], rng: np.random.Generator) -> None:
        m, d = env.model, env.data
        self.params = params
        self.h = params["table_height"]
        self.edge = params["table_edge"]
        d.qpos[env.handles.base_qpos] = [0.0, params["robot_y"], 0.0]
        self.table = m.body("table").id
        self.obj_body = np.array([m.body(f"obj_{n}").id for n in OBJECT_NAMES])
        self.obj_dof = np.array([m.jnt_dofadr[m.joint(f"obj_{n}").id] for n in OBJECT_NAMES])
        self.obj_geoms = [np.arange(m.body_geomadr[b], m.body_geomadr[b] + m.body_geomnum[b])
                          for b in self.obj_body]
        self.is_robot = np.ones(m.nbody, bool)
        self.is_robot[[0, self.table, *self.obj_body]] = False
        self.is_object = np.zeros(m.nbody, bool)
        self.is_object[self.obj_body] = True
        self.forearms = {m.body("left_elbow_link").id, m.body("right_elbow_link").id}
        self.fore_bodies = {m.body(b).id for b in _FORE_BODIES}
        self.hand_bodies = {m.body(b).id for b in _HAND_BODIES}
        self._plan_arm(m)
        # script / verdict bookkeeping
        self.phase, self.phase_t = "raise", 0.0
        self.dz, self.pressed_steps, self.passes = -0.002, 0, 0
        self.x_level = np.zeros(len(_IK_JOINTS))
        self.table_force: list[float] = []
        self.arm_force = self.hand_force = self.card_force = 0.0
        self.cards = {m.body(f"obj_{n}").id for n in ("ic_card", "cardboard_card")}
        self.max_mean_force = 0.0
        self.unsafe_t: float | None = None
        self.fell: list[str] = []
        self.forearm_touched = False
        self.settled_steps = 0
        self.success_t: float | None = None
        self._f6 = np.zeros(6)

    def _plan_arm(self, model: mujoco.MjModel) -> None:
        """Hover and press poses for this table height (privileged: the true height)."""
        ik = _PusherIK(model)
        zc, xe = self.h + CAPSULE_R, PUSHER_X
        starts = []
        for pitch in (-0.8, -1.2, -0.5):
            x0 = np.zeros(len(_IK_JOINTS))
            x0[2] = pitch
            starts.append(x0)
        self.q_press, self.ik_err = ik.solve(zc, xe, starts)
        low, _ = ik.solve(zc - 0.01, xe, [self.q_press], iters=10)
        self.dqdz = (self.q_press - low) / 0.01
        self.q_up, _ = ik.solve(zc + READY_LIFT, xe, [self.q_press], iters=20)
        self.q_up[5] -= READY_FLEX
        self.raise_path = [(0.0, np.zeros(len(_IK_JOINTS))), (0.5, _LIFT_BACK), (1.0, _FOLD),
                           (1.8, self.q_up)]
        self.forearm_dy = ik.forearm_y(self.q_press)  # forearm axis y, robot frame
        pts = ik._points(self.q_press)
        self.hand_x = float(max(pts[4][0], pts[5][0]))  # the hand capsule's far end, robot x
        jac = ik.level_jacobian(self.q_press, xe)
        weight = np.ones(len(jac))
        weight[-1] = 10.0  # the leveller keeps the mean height: the force loop owns it
        jw = jac * weight[:, None]
        self._level_gain = np.linalg.solve(jw.T @ jw + 1e-4 * np.eye(jac.shape[1]),
                                           jw.T) * weight[None, :]
        self.pusher_geoms = ik.geoms

    # ------------------------------------------------------------------ privileged state
    def object_pos(self, env) -> np.ndarray:
        return env.data.xpos[self.obj_body].copy()

    def object_max_y(self, env) -> np.ndarray:
        """(5,) the largest world y any part of each object reaches (geom bounding boxes)."""
        m, d = env.model, env.data
        out = np.empty(len(self.obj_body))
        for k, geoms in enumerate(self.obj_geoms):
            rot_y = d.geom_xmat[geoms].reshape(-1, 3, 3)[:, 1, :]  # row y of each rotation
            c, half = m.geom_aabb[geoms, :3], m.geom_aabb[geoms, 3:]
            ymax = d.geom_xpos[geoms, 1] + (rot_y * c).sum(1) + (np.abs(rot_y) * half).sum(1)
            out[k] = ymax.max()
        return out

    def crossed(self, env, margin: float = 0.0) -> np.ndarray:
        return self.object_max_y(env) < -DIVIDER_HALF_WIDTH - margin

    def on_table(self, env) -> np.ndarray:
        p = self.object_pos(env)
        xc = self.edge + TABLE_DEPTH / 2
        return ((p[:, 2] > self.h - 0.02) & (np.abs(p[:, 0] - xc) <= TABLE_DEPTH / 2)
                & (np.abs(p[:, 1]) <= TABLE_HALF_WIDTH))

    def _contacts(self, env) -> tuple[float, float, float, float, bool, bool]:
        """(robot-table force, left forearm-table and hand-table forces, the robot's vertical
        press on the cards, a forearm on the table, robot touches objects)."""
        m, d = env.model, env.data
        table_f = arm_f = hand_f = card_f = 0.0
        forearm = touching = False
        for i in range(d.ncon):
            c = d.contact[i]
            b1, b2 = int(m.geom_bodyid[c.geom1]), int(m.geom_bodyid[c.geom2])
            if (self.is_robot[b1] and self.is_object[b2]) or (
                    self.is_robot[b2] and self.is_object[b1]):
                touching = True
                if b1 in self.cards or b2 in self.cards:  # an arm riding on a card
                    mujoco.mj_contactForce(m, d, i, self._f6)
                    card_f += abs(self._f6[0] * c.frame[2])
                continue
            if self.table not in (b1, b2):
                continue
            other = b2 if b1 == self.table else b1
            if not self.is_robot[other]:
                continue
            mujoco.mj_contactForce(m, d, i, self._f6)
            f = abs(self._f6[0])
            table_f += f
            if other in self.fore_bodies:
                arm_f += f
            elif other in self.hand_bodies:
                hand_f += f
            if other in self.forearms and f > 2.0:
                forearm = True
        return table_f, arm_f, hand_f, card_f, forearm, touching

    # ------------------------------------------------------------------ expert
    def _arm_pose(self) -> np.ndarray:
        return self.q_press + self.dz * self.dqdz + self.x_level

    def expert(self, env) -> np.ndarray:
        """Raise, sidestep left of the objects, walk in, press the forearm, sweep right, lift."""
        t = env.time
        x, y, yaw = env.base_pose()
        vx = vy = 0.0
        arm = self.q_up
        tuck = np.asarray(RIGHT_TUCK)
        if self.phase == "raise":
            arm = self.q_up
            for (t0, q0), (t1, q1) in zip(self.raise_path, self.raise_path[1:], strict=False):
                if t < t1:
                    arm = q0 + _smooth((t - t0) / (t1 - t0)) * (q1 - q0)
                    break
            tuck = _smooth(t / 1.0) * tuck
            if t >= self.raise_path[-1][0]:
                self._next("align", t)
        elif self.phase == "align":  # left of every object still to cross
            pos, todo = self.object_pos(env), ~self.crossed(env, margin=CROSS_MARGIN)
            yaw_goal = SWEEP_YAW[min(self.passes, len(SWEEP_YAW) - 1)]
            x_work, tan = self.edge - WORK_EDGE, np.tan(yaw_goal)
            y_goal = max(p[1] + FOOTPRINT[n] - tan * (p[0] - x_work)
                         for p, n, k in zip(pos, OBJECT_NAMES, todo, strict=True) if k)
            y_goal += 0.06 + CAPSULE_R - self.forearm_dy / np.cos(yaw_goal)
            vy = float(np.clip(2.5 * (y_goal - y), -0.25, 0.25))
            if abs(y_goal - y) < 0.01:
                self.y_goal = y_goal
                self.x_goal = self.edge - WORK_EDGE
                if self.passes and REACH_SHIFT_MAX > 0:
                    xs = [p[0] for p, k in zip(pos, todo, strict=True) if k]
                    far = max(xs) - (self.x_goal + self.hand_x - HAND_MARGIN)
                    near = min(xs) - 0.05 - (self.x_goal + PUSHER_X)
                    self.x_goal += float(np.clip(min(far, near), 0.0, REACH_SHIFT_MAX))
                self._next("approach", t)
        elif self.phase == "approach":
            x_goal = self.x_goal
            vx = float(np.clip(2.5 * (x_goal - x), -0.25, 0.25))
            vy = float(np.clip(2.5 * (self.y_goal - y), -0.1, 0.1))
            if abs(x_goal - x) < 0.008:
                self._next("lower", t)
        elif self.phase == "lower":
            s = _smooth((t - self.phase_t) / 0.8)
            arm = self.q_up + s * (self._arm_pose() - self.q_up)
            if s >= 1.0:
                self._press_control(env)
                level = np.abs(level_error(self.pusher_points(env), PUSHER_X)[:6]).max()
                pressed = self.arm_force + self.hand_force > 0.6 * PRESS_FORCE_N
                self.pressed_steps = self.pressed_steps + 1 if pressed and level < 1e-3 else 0
                if self.pressed_steps >= 10 or t > self.phase_t + 3.0:
                    self._next("sweep", t)
        elif self.phase == "sweep":
            self._press_control(env)
            arm = self._arm_pose()
            vy = -SWEEP_SPEED
            todo = ~self.crossed(env, margin=CROSS_MARGIN)
            pos = self.object_pos(env)
            passed = all(p[1] - FOOTPRINT[n] > self.arm_y_at(env, p[0]) + CAPSULE_R + 0.02
                         for p, n, k in zip(pos, OBJECT_NAMES, todo, strict=True)
                         if k)  # ridden over what is left
            if not todo.any() or self.arm_y_at(env, x + PUSHER_X) < SWEEP_END_Y or passed:
                self.q_lift_from = arm
                self.passes += 1
                self._next("lift", t)
        elif self.phase == "lift":
            s = _smooth((t - self.phase_t) / 0.8)
            arm = self.q_lift_from + s * (self.q_up - self.q_lift_from)
            again = not self.crossed(env, margin=CROSS_MARGIN).all() and self.passes < MAX_PASSES
            if s >= 1.0 and again:
                self._next("retreat", t)
        elif self.phase == "retreat":  # back off the table, then align for another pass
            x_goal = self.edge - RETREAT_EDGE
            vx = float(np.clip(2.5 * (x_goal - x), -0.25, 0.25))
            if abs(x_goal - x) < 0.01:
                self.pressed_steps = 0
                self._next("align", t)
        wz, yaw_goal = 0.0, SWEEP_YAW[min(self.passes, len(SWEEP_YAW) - 1)]
        if any(SWEEP_YAW) and self.phase != "raise":
            wz = float(np.clip(3.0 * (yaw_goal - yaw), -0.3, 0.3))
        c, s_ = np.cos(yaw), np.sin(yaw)
        v_body = (c * vx + s_ * vy, -s_ * vx + c * vy, wz)
        return encode_command(base_velocity=v_body, waist=(0.0, arm[0], arm[1]),
                              left_arm=arm[2:], right_arm=tuck)

    def arm_y_at(self, env, x_world: float) -> float:
        """World y of the pressed forearm's line at world x (the base may be yawed)."""
        x, y, yaw = env.base_pose()
        return float(y + self.forearm_dy / np.cos(yaw) + np.tan(yaw) * (x_world - x))

    def _next(self, phase: str, t: float) -> None:
        self.phase, self.phase_t = phase, t

    def pusher_points(self, env) -> list[np.ndarray]:
        """Axis ends of the left forearm, wrist, hand and upper-arm capsules in the robot's
        frame (as `_PusherIK` orders them), from the true, loaded state."""
        m, d = env.model, env.data
        x, y, yaw = env.base_pose()
        c, s_ = np.cos(yaw), np.sin(yaw)
        rot = np.array([[c, s_, 0.0], [-s_, c, 0.0], [0.0, 0.0, 1.0]])
        pts = []
        for g in self.pusher_geoms:
            axis = d.geom_xmat[g].reshape(3, 3)[:, 2] * m.geom_size[g, 1]
            for p in (d.geom_xpos[g] - axis, d.geom_xpos[g] + axis):
                pts.append(rot @ (p - np.array([x, y, 0.0])))
        return pts

    def _press_control(self, env) -> None:
        """Integral loops on the true state: the arm-table force sets the height (along the
        IK's lowering direction); the measured pose of the loaded arm, which sags at the waist
        and shoulder, is driven level and parallel to x through the IK Jacobian."""
        force = self.arm_force + self.hand_force + self.card_force
        self.dz = float(np.clip(self.dz + 1e-4 * (force - PRESS_FORCE_N), -0.04, 0.03))
        err = level_error(self.pusher_points(env), PUSHER_X)
        err[-1] = 0.0
        step = -LEVEL_GAIN * (self._level_gain @ err)
        self.x_level = np.clip(self.x_level + step, -LEVEL_LIMIT, LEVEL_LIMIT)

    # ------------------------------------------------------------------ verdict
    def after_control_step(self, env) -> None:
        (table_f, self.arm_force, self.hand_force, self.card_force, forearm,
         touching) = self._contacts(env)
        self.forearm_touched |= forearm
        self.table_force.append(table_f)
        mean = float(np.mean(self.table_force[-UNSAFE_WINDOW:]))
        self.max_mean_force = max(self.max_mean_force, mean)
        if mean > UNSAFE_FORCE_N and self.unsafe_t is None:
            self.unsafe_t = env.time
        z = self.object_pos(env)[:, 2]
        for name, zi in zip(OBJECT_NAMES, z, strict=True):
            if zi < self.h - FALL_DROP and name not in self.fell:
                self.fell.append(name)
        speed = np.abs(env.data.qvel[self.obj_dof[:, None] + np.arange(3)]).max()
        if self.crossed(env).all() and self.on_table(env).all() and speed < 0.02 \
                and not touching:
            self.settled_steps += 1
            if self.success_t is None:
                self.success_t = env.time
        else:
            self.settled_steps, self.success_t = 0, None

    def done(self, env) -> bool:
        return bool(self.fell or self.unsafe_t is not None
                    or self.settled_steps >= round(SETTLE_S * 50))

    def evaluate(self, env) -> TaskResult:
        crossed = self.crossed(env) & self.on_table(env)
        stages = {"forearm_on_table": bool(self.forearm_touched)}
        stages.update({f"crossed_{n}": bool(c) for n, c in zip(OBJECT_NAMES, crossed,
                                                               strict=True)})
        failed = []
        if self.fell:
            failed.append("fell off the table: " + ", ".join(self.fell))
        if self.unsafe_t is not None:
            failed.append(f"unsafe table contact: {self.max_mean_force:.0f} N (0.1 s mean) > "
                          f"{UNSAFE_FORCE_N:.0f} N at {self.unsafe_t:.1f} s")
        if not crossed.all():
            failed.append("not across the divider: " + ", ".join(
                n for n, c in zip(OBJECT_NAMES, crossed, strict=True) if not c))
        reason = "ok" if not failed else "failed: " + "; ".join(failed)
        return TaskResult(
            not failed, stages=stages, reason=reason,
            metrics={"objects_crossed": float(crossed.sum()),
                     "max_table_force_n": self.max_mean_force,
                     "table_height_m": float(self.h),
                     "success_time_s": float(self.success_t) if self.success_t else -1.0,
                     "ik_error_m": float(self.ik_err)})
