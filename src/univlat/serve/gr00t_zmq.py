"""Isaac-GR00T's ZeroMQ request/reply policy protocol, as a second transport.

Request: msgpack {"endpoint": str, "data": map, "api_token": str (optional)}; arrays travel as
{"__ndarray_class__": True, "as_npy": .npy bytes} and are loaded with allow_pickle=False (no
pickles, ever). Endpoints: `ping`, `get_action` (data: {"observation", "options"}; reply
[action, info]), `reset`, `get_modality_config`, and univlat's `get_metadata` (what the websocket
handshake sends). An error is the reply {"error": message} (a clear message; tracebacks go to
the server log), and the server goes on with the next request.

Robustness: the endpoint is a ROUTER socket that speaks REP's envelope itself (routing frames,
an empty delimiter, the body), not a REP socket. REP keeps a state machine per message, and one
10-byte ZMTP 1.0 packet from a raw TCP peer, or a two-frame request, wedged it for good (poll
says readable, no message ever comes, every later request is lost). Here every whole message is
read at once; one without a delimiter is dropped, a body of several frames gets an error reply,
and a reply to a vanished peer is discarded. Requests up to MAX_REQUEST_BYTES get a reply (an
error above it); libzmq drops a peer whose message exceeds twice that without reading it (the
client then times out). `healthy()` says whether the serving thread is alive, for `/healthz`.

The observation is GR00T's nested form ({"video": {view: (1, 1, H, W, 3)}, "state": {group:
(1, 1, D)}, "language": {key: [[str]]}}, plus "tactile": {device: (1, T, C)},
"tactile_timestamps", "tactile_baseline" and "timestamp"), or the flat univlat schema. State
groups are concatenated in the UNITREE_G1_SONIC order. The action is {"motion_token":
(1, H, 64)}.
"""

from __future__ import annotations

import hmac
import io
import json
import logging
import threading
from typing import Any

import msgpack
import numpy as np
import zmq

from univlat.data.modality import LANGUAGE_KEY, SONIC_STATE_GROUPS
from univlat.serve import schema as S
from univlat.serve.service import PolicyService, UnsafeOutputError, internal_error_message

log = logging.getLogger(__name__)
DEFAULT_PORT = 5550  # where SONIC's VLA client looks for the GR00T server
MAX_REQUEST_BYTES = 8 * 2**20  # as the websocket server: real observations are ~2 MB


def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind in "OVc":
            raise ValueError(f"cannot send dtype {obj.dtype}")
        buf = io.BytesIO()
        np.save(buf, obj, allow_pickle=False)
        return {"__ndarray_class__": True, "as_npy": buf.getvalue()}
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot serialise {type(obj).__name__}")


def _decode(obj: dict) -> Any:
    if obj.get("__ndarray_class__") is True:
        return np.load(io.BytesIO(obj["as_npy"]), allow_pickle=False)
    if obj.get("__ModalityConfig_class__") is True:
        return json.loads(obj["as_json"])
    return obj


def pack(obj: Any) -> bytes:
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def unpack(data: bytes) -> Any:
    try:
        return msgpack.unpackb(data, object_hook=_decode, raw=False)
    except Exception as err:  # np.load raises ValueError for pickled (object) arrays
        raise S.SchemaError(f"malformed request ({type(err).__name__}: {err})") from err


def _first(value: Any, key: str) -> np.ndarray:
    """Strip GR00T's leading batch and time axes: (1, 1, ...) -> (...)."""
    arr = np.asarray(value)
    if arr.ndim < 2 or arr.shape[0] != 1:
        raise S.SchemaError(f"{key}: expected a batch of one (1, T, ...), got {arr.shape}")
    return arr[0]


def flatten_observation(obs: Any) -> dict[str, Any]:
    """GR00T's nested observation -> the flat univlat schema (flat input passes through)."""
    if not isinstance(obs, dict):
        raise S.SchemaError(f"observation: expected a map, got {type(obs).__name__}")
    if "state" not in obs or not isinstance(obs["state"], dict):
        return obs
    flat: dict[str, Any] = {}
    parts = []
    for group, dim in SONIC_STATE_GROUPS:
        if group not in obs["state"]:
            raise S.SchemaError(f"state.{group}: missing; expected groups "
                                f"{[g for g, _ in SONIC_STATE_GROUPS]}")
        x = _first(obs["state"][group], f"state.{group}")[-1]
        if x.shape != (dim,):
            raise S.SchemaError(f"state.{group}: expected {dim} values, got {x.shape}")
        parts.append(x)
    flat[S.STATE] = np.concatenate(parts).astype(np.float32)
    for view, frames in obs.get("video", {}).items():
        flat[S.IMAGE + view] = _first(frames, f"video.{view}")[-1]
    language = obs.get("language", {}).get(LANGUAGE_KEY)
    try:
        flat[S.PROMPT] = language[0][0] if isinstance(language, list) else language
    except (IndexError, TypeError) as err:
        raise S.SchemaError(f"language.{LANGUAGE_KEY}: expected [[str]], got {language!r}") \
            from err
    for dev, frames in obs.get("tactile", {}).items():
        flat[S.TACTILE + dev] = _first(frames, f"tactile.{dev}")
    for dev, times in obs.get("tactile_timestamps", {}).items():
        flat[S.TACTILE_TIMES + dev] = np.asarray(times).reshape(-1)
    for dev, base in obs.get("tactile_baseline", {}).items():
        flat[S.TACTILE_BASELINE + dev] = np.asarray(base).reshape(-1)
    if "timestamp" in obs:
        flat[S.TIMESTAMP] = S.timestamp(obs["timestamp"], "timestamp")
    return flat


class Gr00tZmqServer:
    def __init__(self, service: PolicyService, host: str = "127.0.0.1",
                 port: int = DEFAULT_PORT, api_token: str | None = None,
                 context: zmq.Context | None = None,
                 max_request_bytes: int = MAX_REQUEST_BYTES) -> None:
        self.service, self.api_token = service, api_token
        self.ctx = context or zmq.Context.instance()
        self.host, self.max_request_bytes = host, max_request_bytes
        self.errors = self.socket_resets = 0
        self.socket = self._bind(port)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._fatal: str | None = None

    def _bind(self, port: int) -> zmq.Socket:
        socket = self.ctx.socket(zmq.ROUTER)
        socket.setsockopt(zmq.MAXMSGSIZE, 2 * self.max_request_bytes)
        socket.setsockopt(zmq.LINGER, 0)
        socket.setsockopt(zmq.SNDTIMEO, 1000)  # a peer that never reads never blocks the loop
        if port == 0:
            self.port = socket.bind_to_random_port(f"tcp://{self.host}")
        else:
            socket.bind(f"tcp://{self.host}:{port}")
            self.port = port
        return socket

    def healthy(self) -> tuple[bool, str]:
        """(serving, detail) for the health endpoint."""
        if self._fatal is not None:
            return False, self._fatal
        if self._thread is None or not self._thread.is_alive():
            return False, "serving thread not running"
        return True, f"port {self.port}"

    def modality_config(self) -> dict[str, Any]:
        """The served checkpoint's modality config: a GR00T N1.7 checkpoint's own for its
        embodiment (N1.7's video, state, action, language), else ours; tactile beside."""
        spec = self.service.spec
        gr00t = self.service.gr00t
        if gr00t is not None and gr00t.modality("state"):
            cfg = {k: gr00t.modality(k) for k in ("video", "state", "action", "language")
                   if gr00t.modality(k)}
            if spec.history:
                cfg["tactile"] = {"delta_indices": list(range(-spec.history + 1, 1)),
                                  "modality_keys": list(spec.devices)}
            return {k: {"__ModalityConfig_class__": True, "as_json": json.dumps(v)}
                    for k, v in cfg.items()}
        cfg = {"video": {"delta_indices": [0], "modality_keys": list(spec.views)},
               "state": {"delta_indices": [0], "modality_keys": [g for g, _ in SONIC_STATE_GROUPS]},
               "action": {"delta_indices": list(range(self.service.horizon)),
                          "modality_keys": ["motion_token"]},
               "language": {"delta_indices": [0], "modality_keys": [LANGUAGE_KEY]}}
        if spec.history:
            cfg["tactile"] = {"delta_indices": list(range(-spec.history + 1, 1)),
                              "modality_keys": list(spec.devices)}
        return {k: {"__ModalityConfig_class__": True, "as_json": json.dumps(v)}
                for k, v in cfg.items()}

    def handle(self, raw: bytes) -> Any:
        request = unpack(raw)
        if not isinstance(request, dict) or not isinstance(request.get("endpoint"), str):
            raise S.SchemaError("request: expected a map with an 'endpoint' string")
        if self.api_token is not None:
            token = request.get("api_token")
            given = token.encode("utf-8", "replace") if isinstance(token, str) else b""
            if not hmac.compare_digest(given, self.api_token.encode("utf-8")):
                raise PermissionError("invalid or missing api_token")
        endpoint, data = request["endpoint"], request.get("data") or {}
        if endpoint == "ping":
            return {"status": "ok", "message": "univlat policy server"}
        if endpoint == "reset":
            self.service.reset()
            return {}
        if endpoint == "get_modality_config":
            return self.modality_config()
        if endpoint == "get_metadata":  # univlat's addition: what the websocket handshake says
            return self.service.metadata()
        if endpoint == "get_action":
            if not isinstance(data, dict) or "observation" not in data:
                raise S.SchemaError("get_action: data must carry an 'observation'")
            result = self.service.infer(flatten_observation(data["observation"]))
            return [{"motion_token": result["actions"][None]},
                    {"policy_timing": result["policy_timing"]}]
        raise S.SchemaError(f"unknown endpoint {endpoint!r:.60}; expected ping, get_action, "
                            "reset, get_modality_config, get_metadata")

    def reply_to(self, frames: list[bytes]) -> bytes:
        """The reply to one whole request (every failure becomes an error reply)."""
        try:
            if len(frames) != 1:
                raise S.SchemaError(f"request: expected one msgpack frame, got {len(frames)}")
            if len(frames[0]) > self.max_request_bytes:
                raise S.SchemaError(f"request of {len(frames[0])} bytes exceeds the limit of "
                                    f"{self.max_request_bytes}")
            return pack(self.handle(frames[0]))
        except Exception as err:
            self.errors += 1
            if isinstance(err, S.SchemaError | PermissionError | UnsafeOutputError):
                log.warning("zmq request refused: %s", err)
                message = f"{type(err).__name__}: {err}"
            else:
                log.exception("zmq request failed")
                message = internal_error_message(err)
            return pack({"error": message})

    def _serve_once(self) -> None:
        if not self.socket.poll(100):
            return
        message = self.socket.recv_multipart(zmq.NOBLOCK)  # whole messages only, never a part
        try:  # [peer id, routing frames..., b"", body frames...], as a REQ peer frames it
            split = message.index(b"", 1)
        except ValueError:
            self.errors += 1
            log.warning("zmq message of %d frame(s) without an envelope delimiter dropped",
                        len(message))
            return
        reply = self.reply_to(message[split + 1:])
        try:
            self.socket.send_multipart([*message[:split + 1], reply], zmq.NOBLOCK)
        except zmq.ZMQError as err:  # the peer vanished or does not read: drop the reply
            log.warning("zmq reply not delivered (%s)", err)

    def _reset_socket(self) -> None:
        self.socket.close(linger=0)
        self.socket_resets += 1
        self.socket = self._bind(self.port)

    def serve_forever(self) -> None:
        log.info("serving GR00T ZeroMQ endpoints on port %d", self.port)
        try:
            while not self._stop.is_set():
                try:
                    self._serve_once()
                except zmq.Again:
                    continue
                except zmq.ZMQError as err:
                    log.warning("zmq endpoint error (%s); rebinding", err)
                    self._reset_socket()
        except Exception as err:  # cannot even rebind: say so on /healthz
            self._fatal = f"{type(err).__name__}: {err}"
            log.exception("the ZeroMQ endpoint stopped")
        finally:
            self.socket.close(linger=0)

    def start(self) -> Gr00tZmqServer:
        self._thread = threading.Thread(target=self.serve_forever, name="univlat-zmq-server",
                                        daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)


class Gr00tZmqClient:
    """A REQ client for the endpoints above (GR00T's own PolicyClient works as well)."""

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT,
                 api_token: str | None = None, timeout_ms: int = 15000,
                 context: zmq.Context | None = None) -> None:
        self.ctx = context or zmq.Context.instance()
        self.endpoint, self.api_token, self.timeout_ms = f"tcp://{host}:{port}", api_token, \
            timeout_ms
        self._connect()
        self._metadata: dict[str, Any] | None = None

    @property
    def metadata(self) -> dict[str, Any]:
        """The served policy's metadata (univlat servers only; {} from another GR00T server)."""
        if self._metadata is None:
            try:
                self._metadata = self.call("get_metadata")
            except RuntimeError:
                self._metadata = {}
        return self._metadata

    def _connect(self) -> None:
        self.socket = self.ctx.socket(zmq.REQ)
        self.socket.setsockopt(zmq.RCVTIMEO, self.timeout_ms)
        self.socket.setsockopt(zmq.LINGER, 0)
        self.socket.connect(self.endpoint)

    def call(self, endpoint: str, data: dict | None = None) -> Any:
        request: dict[str, Any] = {"endpoint": endpoint}
        if data is not None:
            request["data"] = data
        if self.api_token:
            request["api_token"] = self.api_token
        self.socket.send(pack(request))
        try:
            reply = unpack(self.socket.recv())
        except zmq.Again:
            self.socket.close()
            self._connect()  # a REQ socket is stuck after a lost reply
            raise TimeoutError(f"{self.endpoint}: no reply within {self.timeout_ms} ms") from None
        if isinstance(reply, dict) and "error" in reply:
            raise RuntimeError(f"policy server error: {reply['error']}")
        return reply

    def ping(self) -> bool:
        return self.call("ping").get("status") == "ok"

    def infer(self, observation: dict[str, Any]) -> dict[str, Any]:
        """The websocket client's interface: flat observation in, {"actions": (H, A)} out."""
        action, info = self.call("get_action", {"observation": observation, "options": None})
        return {"actions": np.asarray(action["motion_token"])[0], **info}

    def close(self) -> None:
        self.socket.close(linger=0)
