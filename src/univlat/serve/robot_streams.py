"""The robot's sensor streams besides SONIC's state: the skin garment and the head camera.

- Skin (univlat's stream; the JQ driver's own API is not public, so a small bridge on the robot
  republishes it): ZeroMQ PUB on port 5558, one frame per device sample,
  b"skin" + msgpack {"device": str, "t": float seconds, "counts": bytes (uint8 per channel)}.
- Camera (the layout of SONIC's image stream): ZeroMQ PUB on port 5555, msgpack
  {"timestamps": {view: t}, "images": {view: JPEG bytes}}.

`RobotStreams` subscribes to these and to `g1_debug`, keeps the newest state and images and a
`TactileBuffer`, and assembles observations in the policy server's schema.
"""

from __future__ import annotations

import io
import logging
import threading
import time
from collections.abc import Callable

import msgpack
import numpy as np
import zmq

from univlat.serve import schema as S
from univlat.serve.sonic import STATE_PORT, StateSubscriber, proprio_from_g1_debug
from univlat.serve.tactile_buffer import TactileBuffer

log = logging.getLogger(__name__)
SKIN_TOPIC = b"skin"
SKIN_PORT = 5558
CAMERA_PORT = 5555


def pack_skin_frame(device: str, counts: np.ndarray, t: float) -> bytes:
    counts = np.asarray(counts)
    if counts.dtype != np.uint8:
        raise ValueError(f"skin frame of {device!r}: expected uint8 counts, got {counts.dtype}")
    return SKIN_TOPIC + msgpack.packb({"device": device, "t": float(t),
                                       "counts": counts.tobytes()}, use_bin_type=True)


def parse_skin_frame(frame: bytes) -> tuple[str, np.ndarray, float]:
    if not frame.startswith(SKIN_TOPIC):
        raise ValueError(f"skin frame: expected topic {SKIN_TOPIC!r}, got {frame[:8]!r}")
    msg = msgpack.unpackb(frame[len(SKIN_TOPIC):], raw=False)
    if not isinstance(msg, dict) or not {"device", "t", "counts"} <= set(msg):
        raise ValueError(f"skin frame: expected keys device, t, counts; got {msg!r:.80}")
    return str(msg["device"]), np.frombuffer(msg["counts"], np.uint8), float(msg["t"])


def encode_jpeg(image: np.ndarray, quality: int = 90) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.asarray(image, np.uint8)).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def decode_jpeg(data: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


def pack_camera_frame(images: dict[str, np.ndarray], t: float) -> bytes:
    return msgpack.packb({"timestamps": dict.fromkeys(images, float(t)),
                          "images": {k: encode_jpeg(v) for k, v in images.items()}},
                         use_bin_type=True)


def parse_camera_frame(frame: bytes) -> dict[str, np.ndarray]:
    msg = msgpack.unpackb(frame, raw=False)
    if not isinstance(msg, dict) or not isinstance(msg.get("images"), dict):
        raise ValueError("camera frame: expected a map with an 'images' map")
    return {str(k): decode_jpeg(v) for k, v in msg["images"].items()}


class RobotStreams:
    """Subscribes to state, skin and camera; a background thread keeps the newest of each."""

    def __init__(self, host: str = "127.0.0.1", devices: dict[str, int] | None = None,
                 views: tuple[str, ...] = S.DEFAULT_VIEWS, history: int = 4,
                 hands: str = "zeros", state_port: int = STATE_PORT,
                 skin_port: int = SKIN_PORT, camera_port: int = CAMERA_PORT,
                 clock: Callable[[], float] = time.monotonic,
                 context: zmq.Context | None = None) -> None:
        self.ctx = context or zmq.Context.instance()
        self.clock, self.views, self.hands = clock, tuple(views), hands
        self.devices = dict(devices or {})
        self.buffer = TactileBuffer(self.devices, history) if self.devices else None
        self.state_sub = StateSubscriber(f"tcp://{host}:{state_port}", context=self.ctx)
        self.skin_sock = self.ctx.socket(zmq.SUB)
        self.skin_sock.setsockopt(zmq.SUBSCRIBE, SKIN_TOPIC)
        self.skin_sock.connect(f"tcp://{host}:{skin_port}")
        self.cam_sock = self.ctx.socket(zmq.SUB)
        self.cam_sock.setsockopt(zmq.CONFLATE, 1)
        self.cam_sock.setsockopt(zmq.SUBSCRIBE, b"")
        self.cam_sock.connect(f"tcp://{host}:{camera_port}")
        self.state: dict | None = None
        self.state_time: float | None = None
        self.images: dict[str, np.ndarray] = {}
        self.errors = 0
        self._lock = threading.Lock()
        self._running = True
        self._thread = threading.Thread(target=self._receive, name="univlat-streams",
                                        daemon=True)
        self._thread.start()

    def _receive(self) -> None:
        poller = zmq.Poller()
        poller.register(self.skin_sock, zmq.POLLIN)
        poller.register(self.cam_sock, zmq.POLLIN)
        while self._running:
            state = self.state_sub.latest(timeout_ms=0)
            if state is not None:
                with self._lock:
                    self.state, self.state_time = state, self.clock()
            try:
                events = dict(poller.poll(5))
            except zmq.ZMQError:
                break
            try:
                while self.skin_sock in events and self.skin_sock.poll(0):
                    device, counts, _ = parse_skin_frame(self.skin_sock.recv())
                    if self.buffer is not None and device in self.devices:
                        with self._lock:
                            self.buffer.push(device, counts, self.clock())
                if self.cam_sock in events:
                    images = parse_camera_frame(self.cam_sock.recv())
                    with self._lock:
                        self.images.update(images)
            except (ValueError, zmq.ZMQError) as err:
                self.errors += 1
                log.warning("dropped a malformed sensor frame: %s", err)

    def ready(self) -> bool:
        with self._lock:
            skin_ok = self.buffer is None or self.buffer.ready()
            return (self.state is not None and skin_ok
                    and all(v in self.images for v in self.views))

    def wait_ready(self, timeout_s: float = 10.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not self.ready():
            if time.monotonic() > deadline:
                missing = [n for n, ok in (("g1_debug state", self.state is not None),
                                           ("skin calibration",
                                            self.buffer is None or self.buffer.ready()),
                                           ("camera views",
                                            all(v in self.images for v in self.views)))
                           if not ok]
                raise TimeoutError(f"robot streams not ready after {timeout_s} s: no "
                                   f"{', '.join(missing)}")
            time.sleep(0.01)

    def observation(self, prompt: str, t: float) -> dict:
        """An observation in the server's schema, taken at time t (the loop's clock)."""
        with self._lock:
            if self.state is None:
                raise RuntimeError("no g1_debug state received yet")
            obs: dict = {S.PROMPT: prompt, S.TIMESTAMP: float(t),
                         S.STATE: proprio_from_g1_debug(self.state, hands=self.hands)}
            for v in self.views:
                obs[S.IMAGE + v] = self.images[v]
            if self.buffer is not None:
                frames, times = self.buffer.window(t)
                for d in self.devices:
                    obs[S.TACTILE + d] = frames[d]
                    obs[S.TACTILE_TIMES + d] = times[d]
                    obs[S.TACTILE_BASELINE + d] = self.buffer.baseline[d]
        return obs

    def close(self) -> None:
        self._running = False
        self._thread.join(timeout=2)
        self.state_sub.close()
        self.skin_sock.close(linger=0)
        self.cam_sock.close(linger=0)
