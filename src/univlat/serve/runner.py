"""`univlat deploy`: policy client + robot streams + the control loop + SONIC publisher, wired.

Order of operations on the robot: connect to the policy server (its metadata says which skin
devices, history and camera views the checkpoint needs), subscribe to the robot's streams, wait
for the first state, camera frames and the skin calibration (the robot must stand untouched for
`calibration_frames` skin samples), send SONIC `start` (planner off: the VLA drives), run the
50 Hz loop, and send `stop` on exit, whatever ends it.
"""

from __future__ import annotations

import gc
import json
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from univlat.serve.deploy import DeploymentLoop, LoopStats, freeze_heap
from univlat.serve.robot_streams import CAMERA_PORT, SKIN_PORT, RobotStreams
from univlat.serve.scheduler import ChunkScheduler, SchedulerSettings
from univlat.serve.sonic import (
    ACTION_PORT,
    STATE_PORT,
    SonicPublisher,
    pack_command_message,
    pack_pose_message,
)
from univlat.serve.validity import TOKEN_BOUND, TOKEN_DIM, ChunkValidator

log = logging.getLogger(__name__)


@dataclass
class DeploySettings:
    prompt: str
    server_host: str = "127.0.0.1"
    server_port: int = 8000
    transport: str = "websocket"  # or "zmq" (Isaac-GR00T endpoints)
    api_key: str | None = None
    robot_host: str = "127.0.0.1"  # where the state, skin and camera streams are published
    action_bind: str = "127.0.0.1"  # this machine's interface SONIC connects to for tokens
    action_port: int = ACTION_PORT
    state_port: int = STATE_PORT
    skin_port: int = SKIN_PORT
    camera_port: int = CAMERA_PORT
    duration_s: float | None = None
    hands: str = "zeros"
    token_bound: float = TOKEN_BOUND
    scheduler: SchedulerSettings = field(default_factory=SchedulerSettings)
    ready_timeout_s: float = 15.0
    connect_timeout_s: float = 30.0
    dry_run: bool = False
    # makes the loop's viewer from the camera views (univlat.viz.live.DeployViz, built by
    # the CLI); None: no viewer
    viz: Callable[[tuple[str, ...]], Any] | None = None


class DryRunSink:
    """Says what would be published on the SONIC socket instead of publishing it."""

    def __init__(self, write: Callable[[str], None]) -> None:
        self.write = write

    def send_token(self, token: np.ndarray, frame_index: int) -> bytes:
        frame = pack_pose_message(token, frame_index)
        t = np.asarray(token, np.float32)
        self.write(f"pose v4 frame_index={frame_index} token_state f32[1,64] "
                   f"max|z|={np.abs(t).max():.3f} z[:4]={np.round(t[:4], 3).tolist()} "
                   f"({len(frame)} bytes)")
        return frame

    def command(self, **flags: bool) -> None:
        frame = pack_command_message(**flags)
        self.write(f"command v1 {json.dumps(flags)} ({len(frame)} bytes)")


def make_client(s: DeploySettings) -> Any:
    if s.transport == "websocket":
        from univlat.serve.client import WebsocketPolicyClient

        return WebsocketPolicyClient(s.server_host, s.server_port, api_key=s.api_key,
                                     connect_timeout_s=s.connect_timeout_s)
    if s.transport == "zmq":
        from univlat.serve.gr00t_zmq import Gr00tZmqClient

        return Gr00tZmqClient(s.server_host, s.server_port, api_token=s.api_key,
                              timeout_ms=int(s.connect_timeout_s * 1000))
    raise ValueError(f"transport: expected 'websocket' or 'zmq', got {s.transport!r}")


def run_deployment(s: DeploySettings, client: Any | None = None,
                   write: Callable[[str], None] | None = None,
                   until: Callable[[], bool] | None = None) -> LoopStats:
    client = client or make_client(s)
    meta = getattr(client, "metadata", None) or {}
    horizon = int(meta.get("action_horizon", s.scheduler.horizon))
    dim = int(meta.get("action_dim", TOKEN_DIM))
    if dim != TOKEN_DIM:
        raise ValueError(f"policy server action_dim: expected {TOKEN_DIM} (SONIC's motion token), "
                         f"got {dim}; this checkpoint cannot drive SONIC")
    # settings are checked before anything binds a port or talks to the robot
    sched = ChunkScheduler(SchedulerSettings(**{**vars(s.scheduler), "horizon": horizon}),
                           ChunkValidator(horizon, dim, s.token_bound))
    devices = meta.get("tactile_devices", {})
    views = tuple(k.split(".")[-1] for k in meta.get("observation", {})
                  if k.startswith("observation.images.")) or ("ego_view_left", "ego_view_right")
    streams = RobotStreams(s.robot_host, devices=devices, views=views,
                           history=int(meta.get("tactile_history", 4)), hands=s.hands,
                           state_port=s.state_port, skin_port=s.skin_port,
                           camera_port=s.camera_port)
    sink: Any = (DryRunSink(write or log.info) if s.dry_run
                 else SonicPublisher(f"tcp://{s.action_bind}:{s.action_port}",
                                     token_bound=s.token_bound))
    try:
        freeze_heap()  # before the robot starts, not on its first tick
        streams.wait_ready(s.ready_timeout_s)
        log.info("robot streams ready (skin baseline from %s); starting SONIC streaming",
                 "standing calibration" if devices else "no skin")
        if s.dry_run:
            sink.command(start=True, stop=False, planner=False)
        else:
            sink.start(planner=False)
        viz = s.viz(views) if s.viz is not None else None
        loop = DeploymentLoop(client, lambda t: streams.observation(s.prompt, t), sink, sched,
                              viz=viz)
        try:
            return loop.run(s.duration_s, until=until)
        finally:
            if viz is not None:
                viz.close()
            if s.dry_run:
                sink.command(start=False, stop=True, planner=False)
            else:
                sink.stop()
    finally:
        gc.unfreeze()
        streams.close()
        if not s.dry_run:
            sink.close()
