"""Scripted people: a force-controlled palm that touches the robot where a script says.

A kinematic (mocap) hand pressed into a compliant robot fights the contact solver (hundreds of
newtons at nominal zero penetration); a free, gravity-compensated palm pushed with a set force
gives the commanded force, like a person leaning in with a chosen effort.
"""

from __future__ import annotations

import mujoco
import numpy as np

PALM_HALF = (0.012, 0.045, 0.05)  # m: 2.4 x 9 x 10 cm
PALM_MASS = 0.4


def add_palm(spec: mujoco.MjSpec, name: str = "person_palm",
             start=(-0.8, 0.0, 1.0)) -> None:
    body = spec.worldbody.add_body(name=name, pos=list(start), gravcomp=1.0)
    body.add_freejoint(name=name)
    body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, size=list(PALM_HALF),
                  mass=PALM_MASS, rgba=[0.9, 0.7, 0.6, 1], condim=3)


class ForcePalm:
    """Tracks a point on a robot body's surface (in that body's frame) with the palm's face
    normal along `normal`; pushes with `force` newtons along -normal when pressing."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, anchor_body: int,
                 name: str = "person_palm", kp: float = 300.0, kd: float = 20.0) -> None:
        self.model, self.data, self.anchor = model, data, anchor_body
        self.body = model.body(name).id
        joint = model.joint(name).id
        self.qadr, self.dadr = model.jnt_qposadr[joint], model.jnt_dofadr[joint]
        self.kp, self.kd = kp, kd
        self._qerr, self._qinv, self._rv = np.zeros(4), np.zeros(4), np.zeros(3)

    def _frame(self) -> tuple[np.ndarray, np.ndarray]:
        d = self.data
        return d.xpos[self.anchor].copy(), d.xmat[self.anchor].reshape(3, 3).copy()

    def place(self, point: np.ndarray, normal: np.ndarray, gap: float) -> None:
        """Teleport to `gap` metres off the surface point (body frame), at rest."""
        pos, rot = self._frame()
        target = pos + rot @ (np.asarray(point) + np.asarray(normal) * (gap + PALM_HALF[0]))
        d = self.data
        d.qpos[self.qadr : self.qadr + 3] = target
        d.qpos[self.qadr + 3 : self.qadr + 7] = d.xquat[self.anchor]
        d.qvel[self.dadr : self.dadr + 6] = 0

    def apply(self, point: np.ndarray, normal: np.ndarray, force: float,
              gap: float = 0.10) -> None:
        """force > 0: press with that force; otherwise hover `gap` metres off the surface."""
        d = self.data
        pos, rot = self._frame()
        n_world = rot @ np.asarray(normal, float)
        offset = PALM_HALF[0] + (0.0 if force > 0 else gap)
        target = pos + rot @ np.asarray(point, float) + n_world * offset
        p = d.xpos[self.body]
        v = d.qvel[self.dadr : self.dadr + 3]
        f = self.kp * (target - p) - self.kd * v
        if force > 0:  # constant push into the surface instead of position control along n
            f = f - n_world * (f @ n_world) - n_world * (force + 5.0 * (v @ n_world))
        # keep the palm's face parallel to the surface (orientation of the anchor body)
        mujoco.mju_negQuat(self._qinv, d.xquat[self.body])
        mujoco.mju_mulQuat(self._qerr, d.xquat[self.anchor], self._qinv)
        mujoco.mju_quat2Vel(self._rv, self._qerr, 1.0)
        w = d.qvel[self.dadr + 3 : self.dadr + 6]
        d.xfrc_applied[self.body, :3] = f
        d.xfrc_applied[self.body, 3:] = 0.5 * self._rv - 0.02 * (
            d.xmat[self.body].reshape(3, 3) @ w)

    def contact_force(self) -> float:
        """Normal force between the palm and anything, N (privileged)."""
        m, d = self.model, self.data
        f6, total = np.zeros(6), 0.0
        for i in range(d.ncon):
            c = d.contact[i]
            if self.body in (m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]):
                mujoco.mj_contactForce(m, d, i, f6)
                total += abs(f6[0])
        return total
