"""A stand-in for SONIC's motion decoder: 64-dim motion token -> base velocity, waist and arms.

SONIC's real decoder is a learned network and its token an entangled latent: no single
dimension means "forward speed". What matters for the benchmark is that the policy speaks the
same interface (a 64-dim token in [-1, 1) at 50 Hz), that the mapping is fixed, smooth and
documented, and that, as with SONIC, a policy has to get the whole token right.

The token z is read out through a fixed orthonormal projection into a 20-dim command u
(seeded, so every install decodes alike): u = clip(READOUT @ z, -1, 1), READOUT = 2 Q[:, :20]^T
for a fixed random orthogonal Q (64 x 64). The 44 directions orthogonal to the read-out are
ignored (SONIC's latent has directions the decoder barely uses, too). The command is

    u[0:3]   base velocity (vx, vy [m/s], wz [rad/s])      = u * (0.6, 0.3, 0.8)
    u[3:6]   waist (yaw, roll, pitch) offsets [rad]          = u * (0.5, 0.2, 0.4)
    u[6:13]  left arm offsets from the nominal pose [rad]    = u * 1.5
             (shoulder pitch, roll, yaw, elbow, wrist roll, pitch, yaw)
    u[13:20] right arm offsets, same order                   = u * 1.5

`encode_command` is the exact inverse (minimum-norm token) for commands whose token stays in
range; tokens of ordinary commands use a fraction of [-1, 1), uniform random tokens saturate
many commands.

The decoder low-passes joint targets (time constant 40 ms) so a jump between chunks is not a
step into the PD loop, integrates the commanded base velocity into the base servo reference
every physics step (no 50 Hz steps that make a pressed forearm chatter), keeps that reference
within a 10 cm leash of the actual base (a robot blocked by a person does not wind up a
spring), and drives a cosmetic leg gait whose phase advances with the commanded speed.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from univlat.sim.robot import ARM_JOINTS, JOINT_NAMES, WAIST_JOINTS, RobotHandles, nominal_pose

TOKEN_DIM = 64
TOKEN_LOW, TOKEN_HIGH = -1.0, 1.0 - 1e-6  # SONIC's range, [-1, 1)
BASE_SCALE = np.array([0.6, 0.3, 0.8])
WAIST_SCALE = np.array([0.5, 0.2, 0.4])
ARM_SCALE = 1.5
FILTER_TAU = 0.04  # s
BASE_LEASH = 0.10  # m
_WAIST = np.array([JOINT_NAMES.index(j) for j in WAIST_JOINTS])
_ARMS = np.array([JOINT_NAMES.index(j) for j in ARM_JOINTS])
COMMAND_DIM = 20
READOUT_GAIN = 2.0
_Q, _ = np.linalg.qr(np.random.default_rng(64_20).standard_normal((TOKEN_DIM, TOKEN_DIM)))
READOUT = READOUT_GAIN * _Q[:, :COMMAND_DIM].T  # (20, 64), rows orthogonal, norm 2
_LEGS = np.array([i for i, j in enumerate(JOINT_NAMES) if any(p in j for p in ("hip", "knee",
                                                                                 "ankle"))])


def command_to_token(u: np.ndarray) -> np.ndarray:
    """(20,) command in [-1, 1] -> (64,) token (minimum norm, clipped to [-1, 1))."""
    u = np.clip(np.asarray(u, float), -1.0, 1.0)
    z = READOUT.T @ u / READOUT_GAIN**2
    return np.clip(z, TOKEN_LOW, TOKEN_HIGH).astype(np.float32)


def token_to_command(token: np.ndarray) -> np.ndarray:
    """(64,) token -> (20,) command in [-1, 1] (what the decoder executes)."""
    z = np.clip(np.asarray(token, float), TOKEN_LOW, TOKEN_HIGH)
    return np.clip(READOUT @ z, -1.0, 1.0)


def encode_command(base_velocity=(0.0, 0.0, 0.0), waist=(0.0, 0.0, 0.0),
                   left_arm=None, right_arm=None) -> np.ndarray:
    """The token that asks for these physical targets (the decoder's inverse; experts use it).

    `left_arm` / `right_arm` are 7 offsets in radians from the nominal pose."""
    u = np.zeros(COMMAND_DIM)
    u[0:3] = np.asarray(base_velocity) / BASE_SCALE
    u[3:6] = np.asarray(waist) / WAIST_SCALE
    if left_arm is not None:
        u[6:13] = np.asarray(left_arm) / ARM_SCALE
    if right_arm is not None:
        u[13:20] = np.asarray(right_arm) / ARM_SCALE
    return command_to_token(u)


def decode_command(token: np.ndarray) -> dict[str, np.ndarray]:
    """Physical targets of a token: base velocity, waist and arm offsets."""
    u = token_to_command(token)
    return {"base_velocity": u[0:3] * BASE_SCALE, "waist": u[3:6] * WAIST_SCALE,
            "left_arm": u[6:13] * ARM_SCALE, "right_arm": u[13:20] * ARM_SCALE}


class MotionDecoder:
    def __init__(self, model: mujoco.MjModel, handles: RobotHandles, control_dt: float) -> None:
        self.model, self.handles, self.dt = model, handles, control_dt
        self.q_nominal = nominal_pose()
        lo = model.actuator_ctrlrange[handles.actuators, 0]
        hi = model.actuator_ctrlrange[handles.actuators, 1]
        self._lo, self._hi = lo, hi
        self.reset_state(np.zeros(3))

    def reset_state(self, base_pose: np.ndarray) -> None:
        self.base_ref = np.array(base_pose, float)
        self.target = self.q_nominal.copy()
        self.filtered = self.q_nominal.copy()
        self.velocity = np.zeros(3)
        self.phase = 0.0

    def command(self, token: np.ndarray, data: mujoco.MjData) -> None:
        """Take a new token (once per control step)."""
        z = np.asarray(token, float)
        if z.shape != (TOKEN_DIM,):
            raise ValueError(f"motion token: expected shape ({TOKEN_DIM},), got {z.shape}")
        if not np.all(np.isfinite(z)):
            raise ValueError("motion token contains non-finite values")
        u = token_to_command(z)
        self.velocity = u[0:3] * BASE_SCALE
        target = self.q_nominal.copy()
        target[_WAIST] += u[3:6] * WAIST_SCALE
        target[_ARMS] += u[6:20] * ARM_SCALE
        self.target = np.clip(target, self._lo, self._hi)
        # base: the reference (integrated per physics step in `apply`) is leashed to the robot
        vx, vy, _ = self.velocity
        actual = data.qpos[self.handles.base_qpos]
        err = self.base_ref[:2] - actual[:2]
        dist = float(np.linalg.norm(err))
        if dist > BASE_LEASH:
            self.base_ref[:2] = actual[:2] + err * (BASE_LEASH / dist)
        speed = math.hypot(vx, vy)
        if speed > 0.02:
            self.phase += 2 * math.pi * 1.8 * (speed / 0.5) * self.dt

    def apply(self, data: mujoco.MjData, physics_dt: float) -> None:
        """Write actuator controls (every physics step)."""
        alpha = physics_dt / (FILTER_TAU + physics_dt)
        self.filtered += alpha * (self.target - self.filtered)
        # integrate the body-frame velocity every physics step: a smooth ramp, no 50 Hz steps
        vx, vy, wz = self.velocity
        c, s = math.cos(self.base_ref[2]), math.sin(self.base_ref[2])
        self.base_ref += np.array([vx * c - vy * s, vx * s + vy * c, wz]) * physics_dt
        ctrl = self.filtered.copy()
        speed = math.hypot(*self.velocity[:2])
        if speed > 0.02:  # cosmetic gait
            amp = min(speed / 0.5, 1.0)
            for i in _LEGS:
                name = JOINT_NAMES[i]
                sign = 1.0 if name.startswith("left") else -1.0
                wave = sign * math.sin(self.phase)
                if name.endswith("hip_pitch_joint"):
                    ctrl[i] += -0.35 * amp * wave
                elif name.endswith("knee_joint"):
                    ctrl[i] += 0.5 * amp * max(0.0, wave)
                elif name.endswith("ankle_pitch_joint"):
                    ctrl[i] += -0.15 * amp * wave
        data.ctrl[self.handles.actuators] = ctrl
        data.ctrl[self.handles.base_actuators] = self.base_ref


def proprio46(model: mujoco.MjModel, data: mujoco.MjData, handles: RobotHandles) -> np.ndarray:
    """The 46-dim state in GR00T's UNITREE_G1_SONIC order: legs, waist, arms (29 joint
    positions), 14 hand placeholders (the sim's rubber hands have no fingers), gravity in the
    pelvis frame."""
    q = data.qpos[handles.qpos]
    rot = data.xmat[handles.pelvis].reshape(3, 3)
    gravity = rot.T @ np.array([0.0, 0.0, -1.0])
    return np.concatenate([q, np.zeros(14), gravity]).astype(np.float32)
