"""The simulated G1 with whole-body skin, stepped at the robot's control rate.

Physics runs at 500 Hz, the skin is sampled at 100 Hz (raw per-device uint8 counts, as the
garment's driver delivers them), the policy acts at 50 Hz through the motion decoder. An
observation carries exactly the keys of a real G1 recording (`observation.state`,
`observation.tactile.<device>`, `observation.images.ego_view_left/right`), so whatever drives
the real robot drives this.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import mujoco
import numpy as np

from univlat.sim.decoder import MotionDecoder, proprio46
from univlat.sim.robot import PHYSICS_DT, RobotHandles, RobotOptions, build_robot_spec
from univlat.sim.skin import ADCModel, SkinSensor, add_skin
from univlat.sim.tasks.base import Task
from univlat.tactile.layout import SkinLayout, jq_garment

CONTROL_HZ = 50
SKIN_HZ = 100
VIEW_NAMES = ("ego_view_left", "ego_view_right")


@dataclass
class SimSettings:
    camera: bool = True
    camera_size: tuple[int, int] = (64, 64)
    camera_every: int = 5  # the head camera runs at 10 Hz; frames are held in between
    skin: bool = True
    adc: ADCModel = field(default_factory=ADCModel)
    layout: SkinLayout | None = None  # default: the JQ garment


class G1SkinEnv:
    physics_per_control = round(1.0 / (CONTROL_HZ * PHYSICS_DT))  # 10
    physics_per_skin = round(1.0 / (SKIN_HZ * PHYSICS_DT))  # 5

    def __init__(self, task: Task, settings: SimSettings | None = None) -> None:
        self.task = task
        self.settings = settings or SimSettings()
        self.layout = self.settings.layout or jq_garment()
        self.model: mujoco.MjModel | None = None
        self.data: mujoco.MjData | None = None
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}  # one per image size
        self.params: dict[str, Any] = {}

    # ---------------------------------------------------------------- episode
    def reset(self, seed: int) -> dict[str, Any]:
        rng = np.random.default_rng(seed)
        self.rng = rng
        self.seed = seed
        self.params = self.task.sample(rng)
        spec = build_robot_spec(RobotOptions(camera_size=self.settings.camera_size))
        meshes = add_skin(spec, self.layout) if self.settings.skin else []
        self.task.build(spec, self.params)
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        self.handles = RobotHandles.resolve(self.model)
        self.skin = (SkinSensor(self.model, self.layout, meshes, self.settings.adc, seed=seed)
                     if self.settings.skin else None)
        self.decoder = MotionDecoder(self.model, self.handles, 1.0 / CONTROL_HZ)
        self.close()  # the renderers belong to the previous episode's model
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.qpos[self.handles.qpos] = self.decoder.q_nominal
        d.ctrl[self.handles.actuators] = self.decoder.q_nominal
        if self.skin is not None:
            self.skin.new_episode(rng)
        self.task.reset(self, self.params, rng)
        mujoco.mj_forward(m, d)
        self.decoder.reset_state(d.qpos[self.handles.base_qpos].copy())
        self.step_index = 0
        self.skin_times: list[float] = []
        self.skin_frames: list[dict[str, np.ndarray]] = []
        self._views: np.ndarray | None = None
        self._sample_skin()
        return self.observation()

    @property
    def time(self) -> float:
        return float(self.data.time)

    @property
    def max_steps(self) -> int:
        return round(self.task.duration_s * CONTROL_HZ)

    def step(self, token: np.ndarray) -> dict[str, Any]:
        """Apply one motion token for one control period (20 ms)."""
        m, d = self.model, self.data
        self.decoder.command(token, d)
        sensors_off = int(mujoco.mjtDisableBit.mjDSBL_SENSOR)
        for i in range(self.physics_per_control):
            sample = (i + 1) % self.physics_per_skin == 0
            # sensors (the skin's depth maps) are evaluated only on the steps that are read
            if sample:
                m.opt.disableflags &= ~sensors_off
            else:
                m.opt.disableflags |= sensors_off
            self.task.before_physics_step(self)
            self.decoder.apply(d, PHYSICS_DT)
            mujoco.mj_step(m, d)
            if sample:
                self._sample_skin()
        self.step_index += 1
        self.task.after_control_step(self)
        return self.observation()

    def standby_skin_frames(self, n: int) -> list[dict[str, np.ndarray]]:
        """`n` skin samples of the robot standing untouched before the episode's clock starts,
        the world held still (fresh noise, the reset pose): what a deployment calibrates the
        skin baseline on before it sends SONIC `start`, so the episode's first control step
        already has touch, as every demonstration's does. Not part of the episode's stream."""
        if self.skin is None:
            raise RuntimeError("standby skin frames: this simulator has no skin "
                               "(SimSettings.skin is False)")
        if self.step_index != 0:
            raise RuntimeError(f"standby skin frames: only before the episode's first step "
                               f"(the clock has run {self.step_index} control steps)")
        if n < 1:
            raise ValueError(f"standby skin frames: n >= 1 expected, got {n}")
        return [self.skin.read(self.data) for _ in range(n)]

    def _sample_skin(self) -> None:
        if self.skin is None:
            return
        self.skin_frames.append(self.skin.read(self.data))
        self.skin_times.append(self.time)

    # ---------------------------------------------------------------- observation
    def observation(self) -> dict[str, Any]:
        obs: dict[str, Any] = {
            "timestamp": self.time,
            "task": self.task.instruction,
            "observation.state": proprio46(self.model, self.data, self.handles),
        }
        if self.skin_frames:
            for dev, frame in self.skin_frames[-1].items():
                obs[f"observation.tactile.{dev}"] = frame
        if self.settings.camera:
            if self._views is None or self.step_index % self.settings.camera_every == 0:
                self._views = self.render_views()
            for name, img in zip(VIEW_NAMES, self._views, strict=True):
                obs[f"observation.images.{name}"] = img
        return obs

    def render_views(self, size: tuple[int, int] | None = None) -> np.ndarray:
        """(2, H, W, 3) uint8 stereo head-camera views."""
        renderer = self._renderer_of(size or self.settings.camera_size)
        views = []
        for name in VIEW_NAMES:
            renderer.update_scene(self.data, camera=name)
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
            views.append(renderer.render())
        return np.stack(views)

    def render_overview(self, size: tuple[int, int] = (240, 320)) -> np.ndarray:
        """(H, W, 3) third-person view for videos and image strips."""
        renderer = self._renderer_of(size)
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
        cam.trackbodyid = self.handles.torso
        # from the side and behind, close enough that the arms, the garment and whoever
        # touches them fill the frame
        cam.distance, cam.azimuth, cam.elevation = 1.9, self.task.overview_azimuth, -14.0
        renderer.update_scene(self.data, camera=cam)
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        return renderer.render()

    def _renderer_of(self, size: tuple[int, int]) -> mujoco.Renderer:
        """An offscreen renderer per image size, kept for the episode: a video's overview
        rendered after every step must not re-make the cameras' one."""
        key = (int(size[0]), int(size[1]))
        if key not in self._renderers:
            self._renderers[key] = mujoco.Renderer(self.model, *key)
        return self._renderers[key]

    def close(self) -> None:
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers = {}

    # ---------------------------------------------------------------- helpers for tasks
    def base_pose(self) -> np.ndarray:
        """(3,) x, y, yaw of the pelvis."""
        return self.data.qpos[self.handles.base_qpos].copy()

    def base_velocity(self) -> np.ndarray:
        return self.data.qvel[self.handles.base_qvel].copy()

    def contacts_with(self, body: int) -> Iterator[tuple[int, Any, int]]:
        """(contact index, contact, the other body) for every active contact of `body`."""
        m, d = self.model, self.data
        for i in range(d.ncon):
            c = d.contact[i]
            b1, b2 = int(m.geom_bodyid[c.geom1]), int(m.geom_bodyid[c.geom2])
            if body == b1:
                yield i, c, b2
            elif body == b2:
                yield i, c, b1

    def contact_force(self, body_a: int, body_b: int | None = None) -> float:
        """Total normal force between body_a and body_b (any body when None), N."""
        f6 = np.zeros(6)
        total = 0.0
        for i, _, other in self.contacts_with(body_a):
            if body_b is None or other == body_b:
                mujoco.mj_contactForce(self.model, self.data, i, f6)
                total += abs(f6[0])
        return total
