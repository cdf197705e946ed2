"""The simulated G1 behind the real robot's streams, in real time.

It plays the part of SONIC's C++ deployment plus the robot's sensors, so `univlat deploy` drives
it exactly as it drives the G1: motion tokens arrive as Protocol v4 `pose` messages (ZeroMQ SUB
to the client's PUB on 5556), the robot state goes out as `g1_debug` msgpack at 50 Hz (PUB on
5557), the skin as per-device frames at 100 Hz (PUB on 5558) and the stereo head camera as JPEG
at 10 Hz (PUB on 5555).

The episode waits, standing still with its sensors streaming (so the client can calibrate the
skin), until a SONIC `start` command arrives; only then does the task's clock run (a person who
taps the robot's back before anyone listens would fail the trial). Like SONIC it then steps on
its own 50 Hz clock with the newest token received: zeros (standing) before the first, the
last one held when none arrives (a warning after 200 ms), standing after a `stop` command.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import zmq

from univlat.serve.robot_streams import (
    CAMERA_PORT,
    SKIN_PORT,
    pack_camera_frame,
    pack_skin_frame,
)
from univlat.serve.sonic import (
    ACTION_PORT,
    COMMAND_TOPIC,
    POSE_TOPIC,
    STATE_PORT,
    TOKEN_DIM,
    ProtocolError,
    SonicReceiver,
    StatePublisher,
    command_from_message,
    pose_from_message,
)
from univlat.sim.env import CONTROL_HZ, VIEW_NAMES, G1SkinEnv, SimSettings
from univlat.sim.tasks import make_task

log = logging.getLogger(__name__)
TOKEN_TIMEOUT_S = 0.2


@dataclass
class BridgePorts:
    host: str = "127.0.0.1"
    action: int = ACTION_PORT
    state: int = STATE_PORT
    skin: int = SKIN_PORT
    camera: int = CAMERA_PORT


class SimRobotBridge:
    def __init__(self, task: str, seed: int = 0, ports: BridgePorts | None = None,
                 settings: SimSettings | None = None, realtime: bool = True,
                 context: zmq.Context | None = None) -> None:
        self.ports = ports or BridgePorts()
        self.ctx = context or zmq.Context.instance()
        self.env = G1SkinEnv(make_task(task), settings or SimSettings())
        self.seed, self.realtime = seed, realtime
        p = self.ports
        self.receiver = SonicReceiver(f"tcp://{p.host}:{p.action}", context=self.ctx)
        self.state_pub = StatePublisher(f"tcp://{p.host}:{p.state}", context=self.ctx)
        self.skin_pub = self.ctx.socket(zmq.PUB)
        self.skin_pub.bind(f"tcp://{p.host}:{p.skin}")
        self.cam_pub = self.ctx.socket(zmq.PUB)
        self.cam_pub.bind(f"tcp://{p.host}:{p.camera}")
        self.token = np.zeros(TOKEN_DIM, np.float32)
        self.tokens_received = 0
        self.protocol_errors = 0
        self.started = False
        self.stopped = False
        self.executed: list[np.ndarray] = []  # the token applied at each control step
        self._last_token_time: float | None = None
        self._warned_timeout = False

    def _take_messages(self, now: float) -> None:
        for msg in self.receiver.poll(0):
            try:
                if msg.topic == COMMAND_TOPIC:
                    cmd = command_from_message(msg)
                    if cmd.get("stop"):
                        self.stopped = True
                    elif cmd.get("start"):
                        self.started, self.stopped = True, False
                elif msg.topic == POSE_TOPIC:
                    token, _, _ = pose_from_message(msg)
                    self.token = token
                    self.tokens_received += 1
                    self._last_token_time = now
                    self._warned_timeout = False
            except ProtocolError as err:
                self.protocol_errors += 1
                log.warning("ignored a malformed message: %s", err)
        if (self._last_token_time is not None and not self._warned_timeout
                and now - self._last_token_time > TOKEN_TIMEOUT_S):
            log.warning("no motion token for %.0f ms: holding the last one",
                        (now - self._last_token_time) * 1e3)
            self._warned_timeout = True

    def _state(self, token: np.ndarray) -> dict[str, Any]:
        env = self.env
        d, h = env.data, env.handles
        zeros7 = [0.0] * 7
        return {"control_loop_type": "univlat-sim", "index": env.step_index,
                "ros_timestamp": time.time(), "sim_time": env.time,
                "base_quat": d.xquat[h.pelvis].tolist(),
                "base_ang_vel": d.cvel[h.pelvis][:3].tolist(),
                "body_torso_quat": d.xquat[h.torso].tolist(),
                "body_torso_ang_vel": d.cvel[h.torso][:3].tolist(),
                "body_q": d.qpos[h.qpos].tolist(), "body_dq": d.qvel[h.qvel].tolist(),
                "left_hand_q": zeros7, "right_hand_q": zeros7,
                "left_hand_dq": zeros7, "right_hand_dq": zeros7,
                "last_action": d.ctrl[h.actuators].tolist(),
                "token_state": np.asarray(token, float).tolist(),
                "motor_temperature": [30.0] * 58}

    def _publish(self, obs: dict[str, Any], token: np.ndarray, skin_from: int) -> int:
        self.state_pub.publish(self._state(token))
        frames, times = self.env.skin_frames, self.env.skin_times
        for k in range(skin_from, len(frames)):
            for dev, counts in frames[k].items():
                self.skin_pub.send(pack_skin_frame(dev, counts, times[k]))
        if self.env.settings.camera and self.env.step_index % self.env.settings.camera_every == 0:
            views = {v: obs[f"observation.images.{v}"] for v in VIEW_NAMES}
            self.cam_pub.send(pack_camera_frame(views, self.env.time))
        return len(frames)

    def run(self, stop: threading.Event | None = None, max_steps: int | None = None
            ) -> dict[str, Any]:
        """One episode in real time; returns the task's result as a dict."""
        try:
            return self._run(stop, max_steps)
        finally:
            self.env.close()  # the renderer's GL context belongs to this thread

    def _run(self, stop: threading.Event | None, max_steps: int | None) -> dict[str, Any]:
        env = self.env
        obs = env.reset(self.seed)
        period = 1.0 / CONTROL_HZ
        if not self._standby(obs, stop, period):
            return {"task": env.task.name, "seed": self.seed, "success": False,
                    "reason": "never started", "steps": 0, "tokens_received": 0,
                    "protocol_errors": self.protocol_errors}
        skin_sent = len(env.skin_frames)
        start = time.monotonic()
        steps = min(env.max_steps, max_steps or env.max_steps)
        for k in range(steps):
            if stop is not None and stop.is_set():
                break
            if self.realtime:
                delay = start + k * period - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            self._take_messages(time.monotonic())
            token = np.zeros(TOKEN_DIM, np.float32) if self.stopped else self.token
            self.executed.append(token.copy())
            obs = env.step(token)
            skin_sent = self._publish(obs, token, skin_sent)
            if env.task.done(env):
                break
        result = env.task.evaluate(env)
        return {"task": env.task.name, "seed": self.seed, **result.to_dict(),
                "steps": env.step_index, "tokens_received": self.tokens_received,
                "protocol_errors": self.protocol_errors}

    def _standby(self, obs: dict[str, Any], stop: threading.Event | None, period: float
                 ) -> bool:
        """Stream the standing robot (fresh skin noise, the reset pose) until `start`."""
        env, k = self.env, 0
        views = {v: obs[f"observation.images.{v}"] for v in VIEW_NAMES} \
            if env.settings.camera else {}
        t0 = time.monotonic()
        while not self.started:
            if stop is not None and stop.is_set():
                return False
            self.state_pub.publish(self._state(self.token))
            per_control = env.physics_per_control // env.physics_per_skin
            for frames in (env.standby_skin_frames(per_control) if env.skin is not None else []):
                for dev, counts in frames.items():
                    self.skin_pub.send(pack_skin_frame(dev, counts, env.time))
            if views and k % env.settings.camera_every == 0:
                self.cam_pub.send(pack_camera_frame(views, env.time))
            k += 1
            time.sleep(max(0.0, t0 + k * period - time.monotonic()))
            self._take_messages(time.monotonic())
        self.token = np.zeros(TOKEN_DIM, np.float32)  # tokens sent before start don't count
        self.tokens_received = 0
        log.info("start received after %.1f s of standby: the episode runs", k * period)
        return True

    def close(self) -> None:
        self.receiver.close()
        self.state_pub.close()
        self.skin_pub.close(linger=0)
        self.cam_pub.close(linger=0)
