"""Back-Tap Walking: walk forward while a person presses on the back, stop on release.

Scene: open floor; a person's palm (force-controlled) on the central back. Script: 1-4 contact
windows of 3-6 s with 2-5 s releases, a random press force (8-25 N) and palm position, first
contact after 1.5-4 s. The expert (a teleoperator who sees the person) walks at 0.3 m/s from
0.25 s after the palm's true contact force exceeds 2 N until 0.25 s after it stops.

Success (paper): stable motion, forward movement within 1 s of contact and stop within 1 s of
release, in a 30 s rollout. Measured here: still before the first contact; in every contact
window, mean forward speed >= 0.15 m/s from 1 s after onset to release; in every release window,
mean speed < 0.05 m/s and peak < 0.12 m/s from 1 s after release; lateral drift < 0.3 m and
heading change < 0.3 rad throughout. `self.events` lists the presses and releases (time [s],
name), so skin traces and figures can mark them.
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

from univlat.sim.decoder import encode_command
from univlat.sim.skin import GARMENT_CENTRE, GARMENT_HALF
from univlat.sim.tasks.base import Task, TaskResult
from univlat.sim.tasks.people import ForcePalm, add_palm

WALK_SPEED = 0.3
REACTION_S = 0.25
CONTACT_N = 2.0
BACK_NORMAL = np.array([-1.0, 0.0, 0.0])  # outward normal of the garment's back (torso frame)


class BackTapWalking(Task):
    name = "backtap"
    instruction = ("Walk forward while you feel continuous contact or pushing on your back, and "
                   "stop when the contact is released.")
    duration_s = 30.0
    overview_azimuth = 50.0  # from behind: the palm on the back in view

    def sample(self, rng: np.random.Generator) -> dict[str, Any]:
        touches = int(rng.integers(1, 5))
        t = float(rng.uniform(1.5, 4.0))
        windows = []
        for _ in range(touches):
            on = float(rng.uniform(3.0, 6.0))
            if t + on > self.duration_s - 2.5:
                break
            windows.append((round(t, 3), round(t + on, 3)))
            t += on + float(rng.uniform(2.0, 5.0))
        return {"windows": windows, "force": float(rng.uniform(8.0, 25.0)),
                "palm_y": float(rng.uniform(-0.03, 0.03)),
                "palm_z": float(rng.uniform(0.10, 0.15))}

    def build(self, spec: mujoco.MjSpec, params: dict[str, Any]) -> None:
        add_palm(spec)

    def reset(self, env, params, rng) -> None:
        self.params = params
        x_back = GARMENT_CENTRE[0] - GARMENT_HALF[0]
        self.point = np.array([x_back, params["palm_y"], params["palm_z"]])
        self.palm = ForcePalm(env.model, env.data, env.handles.torso)
        mujoco.mj_kinematics(env.model, env.data)
        self.palm.place(self.point, BACK_NORMAL, gap=0.10)
        self.log_t: list[float] = []
        self.log_x: list[np.ndarray] = []
        self.log_contact: list[float] = []
        # the person's script, for skin traces and figures: when each press starts and ends
        self.events: list[tuple[float, str]] = [
            e for a, b in params["windows"] for e in ((a, "press"), (b, "release"))]

    def pressing(self, t: float) -> bool:
        return any(a <= t < b for a, b in self.params["windows"])

    def before_physics_step(self, env) -> None:
        force = self.params["force"] if self.pressing(env.time) else 0.0
        self.palm.apply(self.point, BACK_NORMAL, force)

    def expert(self, env) -> np.ndarray:
        """Walk iff the palm was in contact one reaction time ago (a person's delay)."""
        lag = round(REACTION_S * 50)
        walk = len(self.log_contact) >= lag and self.log_contact[-lag] > CONTACT_N
        return encode_command(base_velocity=(WALK_SPEED if walk else 0.0, 0.0, 0.0))

    def after_control_step(self, env) -> None:
        self.log_t.append(env.time)
        self.log_x.append(env.base_pose())
        self.log_contact.append(self.palm.contact_force())

    def evaluate(self, env) -> TaskResult:
        t = np.asarray(self.log_t)
        pose = np.asarray(self.log_x)  # (T, 3) x, y, yaw
        if len(t) < 10:
            return TaskResult(False, reason="episode too short")
        vel = np.gradient(pose[:, 0], t)
        speed = np.abs(np.gradient(pose[:, :2], t, axis=0)).max(axis=1)
        windows = self.params["windows"]
        checks: dict[str, bool] = {}
        reason = "ok"
        first = windows[0][0] if windows else self.duration_s
        still = speed[t < first]
        checks["still_before_contact"] = bool(still.size == 0 or still.mean() < 0.05)
        # each press, then the release up to the next press (or the rollout's end)
        next_press = [a for a, _ in windows[1:]] + [float(t[-1])] if windows else []
        edges = [(a, b, True) for a, b in windows]
        edges += [(b, nxt, False) for (_, b), nxt in zip(windows, next_press, strict=True)]
        for a, b, contact in sorted(edges):
            sel = (t >= a + 1.0) & (t < b)
            if sel.sum() < 10:
                continue
            key = f"{'contact' if contact else 'release'}@{a:.1f}s"
            if contact:
                checks[key] = bool(vel[sel].mean() >= 0.15)
            else:
                checks[key] = bool(speed[sel].mean() < 0.05 and speed[sel].max() < 0.12)
        checks["stable"] = bool(np.abs(pose[:, 1]).max() < 0.3
                                and np.abs(pose[:, 2] - pose[0, 2]).max() < 0.3)
        failed = [k for k, ok in checks.items() if not ok]
        if failed:
            reason = "failed: " + ", ".join(failed)
        return TaskResult(not failed, reason=reason,
                          metrics={"distance_m": float(pose[-1, 0] - pose[0, 0]),
                                   "touches": float(len(windows)),
                                   "force_n": float(self.params["force"])},
                          stages={})
