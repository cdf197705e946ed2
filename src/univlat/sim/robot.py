"""The simulated G1: the vendored 29-DoF model on a planar base with PD joints and a head camera.

Why a planar base: without a balance controller a free-floating G1 under joint PD collapses in
under a second. SONIC's walking is stood in for by three servoed joints (x, y, yaw) that track a
reference the motion decoder integrates from the commanded base velocity; gravity compensation
on every link stands in for the whole-body controller holding posture. Legs move cosmetically
(a gait phase that advances with speed) and do not collide.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import mujoco
import numpy as np

PELVIS_HEIGHT = 0.76  # m, standing pelvis height with knees slightly bent
PHYSICS_DT = 0.002  # 500 Hz
LEG_PARTS = ("hip", "knee", "ankle")

# The 29 joints in Unitree SDK / MuJoCo order (the first 29 entries of the 46-dim proprio).
_LEG = ("hip_pitch", "hip_roll", "hip_yaw", "knee", "ankle_pitch", "ankle_roll")
_ARM = ("shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow", "wrist_roll", "wrist_pitch",
        "wrist_yaw")
JOINT_NAMES: tuple[str, ...] = (
    *(f"{side}_{j}_joint" for side in ("left", "right") for j in _LEG),
    "waist_yaw_joint", "waist_roll_joint", "waist_pitch_joint",
    *(f"{side}_{j}_joint" for side in ("left", "right") for j in _ARM),
)
WAIST_JOINTS = JOINT_NAMES[12:15]
ARM_JOINTS = JOINT_NAMES[15:29]


def _reflected_inertia(rotor: tuple[float, float, float], gear: tuple[float, float, float]
                       ) -> float:
    """Armature of a two-stage planetary actuator seen at the joint."""
    return rotor[0] * (gear[1] * gear[2]) ** 2 + rotor[1] * gear[2] ** 2 + rotor[2]


# Unitree motor families of the G1 (rotor inertias in kg m^2 and gear stages).
_A5020 = _reflected_inertia((0.139e-4, 0.017e-4, 0.169e-4), (1, 1 + 46 / 18, 1 + 56 / 16))
_A7520_14 = _reflected_inertia((0.489e-4, 0.098e-4, 0.533e-4), (1, 4.5, 1 + 48 / 22))
_A7520_22 = _reflected_inertia((0.489e-4, 0.109e-4, 0.738e-4), (1, 4.5, 5))
_A4010 = _reflected_inertia((0.068e-4, 0.0, 0.0), (1, 5, 5))
_NATURAL_FREQ = 10 * 2 * math.pi  # rad/s: PD gains place each joint at 10 Hz ...
_DAMPING_RATIO = 2.0  # ... overdamped


@dataclass(frozen=True)
class JointDrive:
    armature: float
    effort: float  # N m

    @property
    def kp(self) -> float:
        return self.armature * _NATURAL_FREQ**2

    @property
    def kd(self) -> float:
        return 2 * _DAMPING_RATIO * self.armature * _NATURAL_FREQ


_DRIVES = (
    (("elbow", "shoulder_pitch", "shoulder_roll", "shoulder_yaw", "wrist_roll"),
     JointDrive(_A5020, 25.0)),
    (("hip_pitch", "hip_yaw", "waist_yaw"), JointDrive(_A7520_14, 88.0)),
    (("hip_roll", "knee"), JointDrive(_A7520_22, 139.0)),
    (("wrist_pitch", "wrist_yaw"), JointDrive(_A4010, 5.0)),
    (("waist_pitch", "waist_roll", "ankle_pitch", "ankle_roll"), JointDrive(2 * _A5020, 50.0)),
)


def joint_drive(joint: str) -> JointDrive:
    for parts, drive in _DRIVES:
        if any(joint.endswith(f"{p}_joint") for p in parts):
            return drive
    raise KeyError(f"no actuator family for joint {joint!r}")


_NOMINAL = {"hip_pitch": -0.312, "knee": 0.669, "ankle_pitch": -0.363, "elbow": 0.6,
            "left_shoulder_roll": 0.2, "right_shoulder_roll": -0.2, "shoulder_pitch": 0.2}


def nominal_pose() -> np.ndarray:
    """(29,) standing pose: knees bent, elbows at 0.6 rad, arms slightly abducted."""
    out = np.zeros(len(JOINT_NAMES))
    for i, name in enumerate(JOINT_NAMES):
        stem = name[: -len("_joint")]
        for key, value in _NOMINAL.items():
            generic = not key.startswith(("left", "right"))
            if stem == key or (generic and stem.endswith("_" + key)):
                out[i] = value
    return out


def g1_xml_path() -> Path:
    return Path(str(resources.files("univlat.sim") / "assets" / "unitree_g1" / "g1.xml"))


@dataclass(frozen=True)
class RobotOptions:
    arm_gain_scale: float = 4.0  # stiffer arms and waist: the whole-body controller's job
    camera_size: tuple[int, int] = (64, 64)  # (height, width) of each stereo view
    camera_pitch_deg: float = 40.0  # downward tilt of the head camera
    stereo_baseline: float = 0.06  # m


def build_robot_spec(options: RobotOptions | None = None) -> mujoco.MjSpec:
    """The G1 with planar base, 29 joint PD actuators + 3 base servos, gravity compensation
    and two head cameras (`ego_view_left`, `ego_view_right`), on a floor with a light."""
    options = options or RobotOptions()
    spec = mujoco.MjSpec.from_file(str(g1_xml_path()))
    spec.option.timestep = PHYSICS_DT
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST  # Euler drifts silently
    spec.visual.quality.shadowsize = 0
    spec.visual.quality.offsamples = 0
    spec.visual.global_.offheight = max(options.camera_size[0], 240)
    spec.visual.global_.offwidth = max(options.camera_size[1], 320)
    world = spec.worldbody
    # a checkered floor: walking shows as optic flow in the head camera and in videos
    spec.add_texture(name="floor", type=mujoco.mjtTexture.mjTEXTURE_2D,
                     builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER, width=256, height=256,
                     rgb1=[0.42, 0.46, 0.5], rgb2=[0.3, 0.33, 0.37])
    floor_mat = spec.add_material(name="floor", texrepeat=[8, 8], reflectance=0.0)
    floor_mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "floor"
    world.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[20, 20, 0.1],
                   material="floor")
    world.add_light(pos=[0, 0, 3], dir=[0, 0, -1], castshadow=False)
    world.add_light(pos=[2, 1, 2.5], dir=[-0.6, -0.3, -0.7], castshadow=False,
                    diffuse=[0.4, 0.4, 0.4])

    spec.delete(spec.joint("floating_base_joint"))
    pelvis = spec.body("pelvis")
    pelvis.pos = [0, 0, PELVIS_HEIGHT]
    for geom in spec.geoms:  # cosmetic legs
        if geom.name and any(k in geom.name for k in ("hip", "thigh", "shin", "linkage", "foot",
                                                      "pelvis")):
            geom.contype = geom.conaffinity = 0
    for name, axis, kind in (("base_x", [1, 0, 0], mujoco.mjtJoint.mjJNT_SLIDE),
                             ("base_y", [0, 1, 0], mujoco.mjtJoint.mjJNT_SLIDE),
                             ("base_yaw", [0, 0, 1], mujoco.mjtJoint.mjJNT_HINGE)):
        pelvis.add_joint(name=name, type=kind, axis=axis)

    for joint_name in JOINT_NAMES:
        drive = joint_drive(joint_name)
        joint = spec.joint(joint_name)
        joint.armature = drive.armature
        gain = 1.0 if any(p in joint_name for p in LEG_PARTS) else options.arm_gain_scale
        act = spec.add_actuator(name=joint_name[: -len("_joint")], target=joint_name,
                                trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=drive.kp * gain, kv=drive.kd * math.sqrt(gain))
        act.forcelimited = True
        act.forcerange = [-drive.effort, drive.effort]
        act.ctrllimited = True
        act.ctrlrange = joint.range
    # stiff but compliant base servos: contact can push the robot a few millimetres
    for name, kp, kv, limit in (("base_x", 2e4, 2e3, 1000.0), ("base_y", 2e4, 2e3, 1000.0),
                                ("base_yaw", 2e3, 2e2, 300.0)):
        act = spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=kp, kv=kv)
        act.forcelimited = True
        act.forcerange = [-limit, limit]
    for body in spec.bodies:
        if body.name and body.name != "world":
            body.gravcomp = 1.0

    torso = spec.body("torso_link")
    pitch = math.radians(options.camera_pitch_deg)
    fwd_down = [math.sin(pitch), 0, math.cos(pitch)]  # camera "up" axis in the torso frame
    for side, dy in (("left", 0.5), ("right", -0.5)):
        torso.add_camera(name=f"ego_view_{side}", pos=[0.07, dy * options.stereo_baseline, 0.43],
                         fovy=80, xyaxes=[0, -1, 0, *fwd_down])
    return spec


@dataclass
class RobotHandles:
    """Indices into a compiled model, resolved once."""

    qpos: np.ndarray  # (29,) qpos addresses of the joints in JOINT_NAMES order
    qvel: np.ndarray  # (29,)
    actuators: np.ndarray  # (29,)
    base_qpos: np.ndarray  # (3,) x, y, yaw
    base_qvel: np.ndarray
    base_actuators: np.ndarray
    pelvis: int
    torso: int

    @classmethod
    def resolve(cls, model: mujoco.MjModel) -> RobotHandles:
        def jq(name):
            return model.jnt_qposadr[model.joint(name).id]

        def jv(name):
            return model.jnt_dofadr[model.joint(name).id]

        base = ("base_x", "base_y", "base_yaw")
        return cls(
            qpos=np.array([jq(n) for n in JOINT_NAMES]),
            qvel=np.array([jv(n) for n in JOINT_NAMES]),
            actuators=np.array([model.actuator(n[: -len("_joint")]).id for n in JOINT_NAMES]),
            base_qpos=np.array([jq(n) for n in base]), base_qvel=np.array([jv(n) for n in base]),
            base_actuators=np.array([model.actuator(n).id for n in base]),
            pelvis=model.body("pelvis").id, torso=model.body("torso_link").id)
