"""A two-forearm squeeze grip: how a fingerless G1 holds a box it hugs (an interpretation).

The G1's rubber hands have no fingers, so a box is lifted by squeezing it between the forearms.
MuJoCo's soft friction creeps under a sustained load: a box squeezed with 30-40 N per side slid
down the arms (measured, also with impratio 10 or the noslip solver). So while both forearms
press the body with >= `GRIP_N` (true contact force) for 0.2 s, a stiff spring-damper per
forearm (plus a rotational one) holds it at its pose relative to each, with the reaction applied
to the forearm; it lets go as soon as either presses < `GRIP_N` / 3. Any controller, expert or
policy, that squeezes with both arms gets the same grip.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import mujoco
import numpy as np

from univlat.sim.tasks.base import Latch

if TYPE_CHECKING:
    from univlat.sim.env import G1SkinEnv

GRIP_N = 8.0  # N each arm must press for the grip to engage (released below GRIP_N / 3)
GRIP_KP, GRIP_KD = 1500.0, 40.0  # per forearm: N/m, N s/m (x 0.02 m^2 for the rotation)
ENGAGE_S = 0.2  # s both arms must squeeze before the grip holds


class ForearmGrip:
    """Holds `body` in the frames of `forearms` while both squeeze it; one per episode."""

    def __init__(self, body: int, forearms: list[int]) -> None:
        self.body = body
        self.forearms = forearms
        # forearm body -> (body's position, orientation quaternion) in that forearm's frame
        self.held: dict[int, tuple[np.ndarray, np.ndarray]] | None = None
        self._engage = Latch(ENGAGE_S)

    @property
    def engaged(self) -> bool:
        return self.held is not None

    def update(self, env: G1SkinEnv, left_n: float, right_n: float) -> None:
        """Once per control step, with each arm's normal force on the body: engage or let go."""
        d = env.data
        if self.held is None:
            if self._engage.update(left_n >= GRIP_N and right_n >= GRIP_N, env.time):
                self.held = {}
                for arm in self.forearms:
                    ra = d.xmat[arm].reshape(3, 3)
                    rel_p = ra.T @ (d.xpos[self.body] - d.xpos[arm])
                    qinv, rel_q = np.zeros(4), np.zeros(4)
                    mujoco.mju_negQuat(qinv, d.xquat[arm])
                    mujoco.mju_mulQuat(rel_q, qinv, d.xquat[self.body])
                    self.held[arm] = (rel_p, rel_q)
        elif min(left_n, right_n) < GRIP_N / 3:
            self.held = None
            d.xfrc_applied[[self.body, *self.forearms]] = 0

    def apply(self, env: G1SkinEnv) -> None:
        """Before every physics step: the springs' wrench on the body, its reaction on the arms."""
        if self.held is None:
            return
        m, d = env.model, env.data
        body = self.body
        d.xfrc_applied[body] = 0
        for arm, (rel_p, rel_q) in self.held.items():
            pa, ra = d.xpos[arm], d.xmat[arm].reshape(3, 3)
            target = pa + ra @ rel_p
            vel = np.zeros(6)
            mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, body, vel, 0)
            varm = np.zeros(6)
            mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, arm, varm, 0)
            f = GRIP_KP * (target - d.xpos[body]) - GRIP_KD * (vel[3:] - varm[3:])
            qt = np.zeros(4)
            mujoco.mju_mulQuat(qt, d.xquat[arm], rel_q)
            qinv, qerr, rv = np.zeros(4), np.zeros(4), np.zeros(3)
            mujoco.mju_negQuat(qinv, d.xquat[body])
            mujoco.mju_mulQuat(qerr, qt, qinv)
            mujoco.mju_quat2Vel(rv, qerr, 1.0)
            tau = 0.02 * (GRIP_KP * rv - GRIP_KD * (vel[:3] - varm[:3]))
            d.xfrc_applied[body, :3] += f
            d.xfrc_applied[body, 3:] += tau
            d.xfrc_applied[arm, :3] = -f  # the arm carries what it holds
            d.xfrc_applied[arm, 3:] = -tau - np.cross(d.xpos[body] - pa, f)
