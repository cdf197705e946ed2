"""Arm poses from where a forearm should lie: a small damped-least-squares IK for the G1's arms.

A task's expert plans its arm poses once per episode (Cleanup: the sweeping forearm level over
the table, the hugging forearms on the box's walls) from two points, the elbow and the hand's
tip, rather than from joint angles tuned by hand, so a pose stays right when the scene moves.
"""

from __future__ import annotations

import mujoco
import numpy as np

from univlat.sim.robot import JOINT_NAMES, nominal_pose

_SHOULDER_ELBOW = ("shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow")


class ArmIK:
    """Arm joint offsets that put the forearm line (elbow origin -> hand tip) where wanted.

    Solved on a scratch MjData with the base at the origin, so targets are in the base frame
    (x forward, y left, z up from the floor). Only shoulder and elbow move; wrists stay nominal.
    """

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        self.data = mujoco.MjData(model)
        self.q0 = nominal_pose()
        self._qadr = np.array([model.jnt_qposadr[model.joint(n).id] for n in JOINT_NAMES])
        self.base = [model.jnt_qposadr[model.joint(n).id] for n in ("base_x", "base_y",
                                                                    "base_yaw")]
        self.sides = {}
        for side in ("left", "right"):
            idx = [JOINT_NAMES.index(f"{side}_{j}_joint") for j in _SHOULDER_ELBOW]
            dofs = [model.jnt_dofadr[model.joint(JOINT_NAMES[i]).id] for i in idx]
            hand = model.geom(f"{side}_hand_collision").id
            ends = [model.geom_pos[hand] + sgn * self._axis(hand) * model.geom_size[hand][1]
                    for sgn in (1, -1)]
            tip = max(ends, key=np.linalg.norm)  # the end away from the wrist
            lo = model.jnt_range[[model.joint(JOINT_NAMES[i]).id for i in idx], 0]
            hi = model.jnt_range[[model.joint(JOINT_NAMES[i]).id for i in idx], 1]
            self.sides[side] = dict(idx=np.array(idx), dofs=np.array(dofs),
                                    elbow=model.body(f"{side}_elbow_link").id,
                                    hand=model.body(f"{side}_wrist_yaw_link").id,
                                    tip=tip, lo=lo, hi=hi)
        self.reach = self._reach()

    def _reach(self) -> float:
        """Elbow-origin to hand-tip distance (the same for any arm pose: wrists are fixed)."""
        s, d = self.sides["left"], self.data
        d.qpos[self._qadr] = self.q0
        mujoco.mj_kinematics(self.model, d)
        tip = d.xpos[s["hand"]] + d.xmat[s["hand"]].reshape(3, 3) @ s["tip"]
        return float(np.linalg.norm(tip - d.xpos[s["elbow"]]))

    def _axis(self, geom: int) -> np.ndarray:
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, self.model.geom_quat[geom])
        return rot.reshape(3, 3)[:, 2]

    def solve(self, side: str, elbow: np.ndarray, tip: np.ndarray, seed: np.ndarray | None = None,
              iters: int = 80) -> np.ndarray:
        """(7,) offsets from the nominal arm pose (wrists 0) that best reach the two points."""
        s, m, d = self.sides[side], self.model, self.data
        q = self.q0.copy()
        if seed is not None:
            q[s["idx"]] += seed[:4]
        d.qpos[:] = 0
        d.qpos[self.base] = 0
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        for _ in range(iters):
            d.qpos[self._qadr] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            p_e = d.xpos[s["elbow"]].copy()
            p_t = d.xpos[s["hand"]] + d.xmat[s["hand"]].reshape(3, 3) @ s["tip"]
            err = np.concatenate([np.asarray(elbow) - p_e, np.asarray(tip) - p_t])
            mujoco.mj_jac(m, d, jp, jr, p_e, s["elbow"])
            j_e = jp[:, s["dofs"]].copy()
            mujoco.mj_jac(m, d, jp, jr, p_t, s["hand"])
            j_t = jp[:, s["dofs"]].copy()
            jac = np.vstack([j_e, 2.0 * j_t])
            err[3:] *= 2.0  # the hand tip matters more than the elbow
            dq = np.linalg.solve(jac.T @ jac + 1e-3 * np.eye(4), jac.T @ err)
            q[s["idx"]] = np.clip(q[s["idx"]] + np.clip(dq, -0.2, 0.2), s["lo"], s["hi"])
        out = np.zeros(7)
        out[:4] = q[s["idx"]] - self.q0[s["idx"]]
        return out
