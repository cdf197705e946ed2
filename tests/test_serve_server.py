"""Policy server: wire format, request validation, error replies, and both transports."""

from __future__ import annotations

import io
import socket
import time
import urllib.request

import msgpack
import numpy as np
import pytest
from conftest import write_tiny_checkpoint
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from univlat.serve import schema as S
from univlat.serve.client import ServerError, WebsocketPolicyClient
from univlat.serve.gr00t_zmq import Gr00tZmqClient, Gr00tZmqServer
from univlat.serve.service import PolicyService
from univlat.serve.websocket_server import WebsocketPolicyServer
from univlat.serve.wire import WireError, packb, unpackb
from univlat.tactile.layout import jq_garment
from univlat.tactile.preprocess import TactilePreprocessor


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    ckpt = write_tiny_checkpoint(tmp_path_factory.mktemp("ck") / "ck", "univlat")
    return PolicyService.from_checkpoint(ckpt)


def observation(seed: int = 0, touch: bool = True) -> dict:
    rng = np.random.default_rng(seed)
    obs = {S.PROMPT: "walk forward when touched on the back",
           S.STATE: rng.normal(size=46).astype(np.float32), S.TIMESTAMP: 10.0}
    for v in S.DEFAULT_VIEWS:
        obs[S.IMAGE + v] = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
    for d in jq_garment().devices:
        raw = np.full((4, d.channels), 12, np.uint8)
        if touch:
            raw[-2:, :40] = 90
        obs[S.TACTILE + d.name] = raw
        obs[S.TACTILE_TIMES + d.name] = 10.0 - np.array([0.06, 0.04, 0.02, 0.0])
        obs[S.TACTILE_BASELINE + d.name] = np.full(d.channels, 12.0, np.float32)
    return obs


# ------------------------------------------------------------------ wire
def test_wire_round_trip_and_openpi_layout():
    x = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "s": np.int64(3), "t": "x"}
    y = unpackb(packb(x))
    np.testing.assert_array_equal(y["a"], x["a"])
    assert y["s"] == 3 and y["t"] == "x" and not y["a"].flags.writeable
    raw = msgpack.unpackb(packb({"a": x["a"]}), raw=False)
    assert raw["a"] == {b"__ndarray__": True, b"data": x["a"].tobytes(), b"dtype": "<f4",
                        b"shape": [2, 3]}  # the keys openpi's msgpack_numpy reads


@pytest.mark.parametrize(("payload", "match"), [
    ({b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "|O", b"shape": [1]}, "refused"),
    ({b"__ndarray__": True, b"data": b"\0" * 7, b"dtype": "<f4", b"shape": [2]},
     "expected 8 data bytes, got 7"),
    ({b"__ndarray__": True, b"data": b"", b"dtype": "nonsense", b"shape": [0]}, "unknown"),
    ({b"__ndarray__": True, b"data": b"", b"dtype": "<f4", b"shape": [-1]}, "non-negative"),
])
def test_wire_refuses_dangerous_or_inconsistent_arrays(payload, match):
    with pytest.raises(WireError, match=match):
        unpackb(msgpack.packb(payload, use_bin_type=True))
    with pytest.raises(WireError, match="not a msgpack frame"):
        unpackb(b"\xc1garbage")
    with pytest.raises(WireError, match="refused"):
        packb(np.array([object()]))


# ------------------------------------------------------------------ service
def test_service_applies_the_checkpoint_skin_path(service):
    obs = observation()
    out = service.infer(obs)
    assert out["actions"].shape == (40, 64) and out["actions"].dtype == np.float32
    # the same features through the preprocessor by hand give the same chunk
    skin = TactilePreprocessor.from_dict(service.predictor.normalizer.extras[
        "tactile_preprocessor"])
    devs = [d.name for d in skin.layout.devices]
    frames = {d: obs[S.TACTILE + d] for d in devs}
    base = {d: obs[S.TACTILE_BASELINE + d] for d in devs}
    feats = skin(frames, base)
    assert feats.shape == (4, 144) and feats[-1].sum() > 0 and feats[0].sum() == 0
    parsed = S.parse_observation(obs, service.spec, service.skin)
    np.testing.assert_array_equal(parsed["tactile"], feats)
    service.reset()
    a = service.infer(obs)["actions"]
    service.reset()
    np.testing.assert_array_equal(a, service.infer(obs)["actions"])  # reset restarts the noise


@pytest.mark.parametrize(("edit", "match"), [
    (lambda o: o.pop(S.STATE), "observation.state: missing"),
    (lambda o: o.__setitem__(S.STATE, np.zeros(45)), r"expected shape \(46,\), got \(45,\)"),
    (lambda o: o.__setitem__(S.STATE, np.full(46, np.nan)), "NaN or Inf"),
    (lambda o: o.__setitem__(S.PROMPT, ""), "prompt"),
    (lambda o: o.__setitem__(S.IMAGE + "ego_view_left", np.zeros((8, 8, 3), np.float32)),
     "uint8"),
    (lambda o: o.__setitem__(S.TACTILE + "torso", np.zeros((3, 256))),
     r"observation.tactile.torso: expected shape \(4, 256\)"),
    (lambda o: o.__setitem__(S.TACTILE_TIMES + "torso", np.array([4.0, 3.0, 2.0, 1.0])),
     "non-decreasing"),
    (lambda o: o.__setitem__(S.TIMESTAMP, 10.5), "older than the observation"),
    (lambda o: o.pop(S.TACTILE_BASELINE + "left_arm"), "no saved calibration"),
    (lambda o: o.__setitem__(S.STATE, np.array(["a"] * 46)), "expected numbers"),
])
def test_schema_errors_name_the_key(service, edit, match):
    obs = observation()
    edit(obs)
    with pytest.raises(S.SchemaError, match=match):
        service.infer(obs)


def test_a_jittery_skin_stream_is_accepted_within_the_staleness_limit(service):
    """The robot-side buffer holds the latest sample at or before each 50 Hz grid time; when
    frames arrive in bursts (a loaded machine, a network hiccup) a held sample is older than its
    grid time. Within the staleness limit (60 ms) that is the history the policy was trained
    on (the dataset resampling holds samples the same way) and must be served; beyond it the
    request is refused naming the frame. Fake clock: stamps are given, not measured."""
    from univlat.serve.tactile_buffer import TactileBuffer

    devices = {d.name: d.channels for d in jq_garment().devices}
    buf = TactileBuffer(devices, calibration_frames=1)
    stream = [9.80 + 0.01 * k for k in range(15)] + [10.0]  # 100 Hz, then a 50 ms burst gap
    for t in stream:
        for d, c in devices.items():
            buf.push(d, np.full(c, 12, np.uint8), t)
    obs = observation()
    frames, times = buf.window(10.0)
    # grid 9.94, 9.96, 9.98, 10.00 -> samples 9.94, 9.94, 9.94, 10.00 (held up to 40 ms)
    np.testing.assert_allclose(times["torso"], [9.94, 9.94, 9.94, 10.0])
    for d in devices:
        obs[S.TACTILE + d], obs[S.TACTILE_TIMES + d] = frames[d], times[d]
    assert service.infer(obs)["actions"].shape == (40, 64)
    stream_gap = {d: np.array([9.89, 9.90, 9.92, 10.0]) for d in devices}
    obs_gap = observation()
    for d in devices:
        obs_gap[S.TACTILE_TIMES + d] = stream_gap[d]
    # each frame at most 50 ms older than its grid time (span 0.11 s): served
    assert service.infer(obs_gap)["actions"].shape == (40, 64)
    too_old = observation()
    too_old[S.TACTILE_TIMES + "torso"] = np.array([9.90, 9.91, 9.91, 10.0])  # span 0.10 s
    with pytest.raises(S.SchemaError, match=r"tactile_timestamps.torso: frame 2 is 70 ms older "
                       r"than its 50 Hz grid time"):
        service.infer(too_old)
    no_stamp = observation()
    no_stamp.pop(S.TIMESTAMP)
    for d in devices:
        no_stamp[S.TACTILE_TIMES + d] = stream_gap[d]
    # span 0.11 s: within (T - 1) x 20 ms + the limit
    assert service.infer(no_stamp)["actions"].shape == (40, 64)
    no_stamp[S.TACTILE_TIMES + "torso"] = np.array([9.7, 9.8, 9.9, 10.0])
    with pytest.raises(S.SchemaError, match=r"4 frames span 0\.300 s"):
        service.infer(no_stamp)


# ------------------------------------------------------------------ websocket transport
def test_websocket_metadata_inference_and_error_replies(service):
    with WebsocketPolicyServer(service, port=0, max_request_bytes=2**20) as server:
        with WebsocketPolicyClient(port=server.port) as client:
            assert client.metadata["action_horizon"] == 40
            assert client.metadata["observation"][S.TACTILE + "torso"] == [4, 256]
            out = client.infer(observation())
            assert out["actions"].shape == (40, 64)
            assert out["server_timing"]["infer_ms"] > 0
            assert "prev_total_ms" in client.infer(observation())["server_timing"]
            bad = observation()
            bad[S.STATE] = np.zeros(3)
            with pytest.raises(ServerError, match=r"observation.state: expected shape"):
                client.infer(bad)
            big = observation()
            big[S.IMAGE + "ego_view_left"] = np.zeros((600, 600, 3), np.uint8)
            with pytest.raises(ServerError, match="exceeds the limit"):
                client.infer(big)
            client._ws.send(b"\xc1not msgpack")
            assert "not a msgpack frame" in client._ws.recv()
            client._ws.send("a text frame")
            assert "expected a binary msgpack frame" in client._ws.recv()
            # the same connection still serves
            assert client.infer(observation())["actions"].shape == (40, 64)
        with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/healthz") as r:
            assert r.status == 200 and r.read() == b"OK\nwebsocket: ok\n"
        assert server.errors == 4


def test_websocket_api_key(service):
    with WebsocketPolicyServer(service, port=0, api_key="s3cret") as server:
        with pytest.raises(InvalidStatus, match="401"):
            WebsocketPolicyClient(port=server.port, api_key="wrong")
        with pytest.raises(InvalidStatus, match="401"):
            WebsocketPolicyClient(port=server.port)
        with WebsocketPolicyClient(port=server.port, api_key="s3cret") as client:
            assert client.infer(observation())["actions"].shape == (40, 64)


def test_websocket_survives_vanishing_and_slow_clients(service):
    with WebsocketPolicyServer(service, port=0) as server:
        uri = f"ws://127.0.0.1:{server.port}"
        # a client that sends a request and disconnects before the reply
        with connect(uri, max_size=None) as ws:
            ws.recv()
            ws.send(packb(observation()))
        # a slow client: connected, a request sent, never reads its replies
        slow_client = connect(uri, max_size=None)
        slow = slow_client.__enter__()
        for _ in range(3):
            slow.send(packb(observation()))
        # a client that drops the TCP connection mid-frame
        raw = socket.create_connection(("127.0.0.1", server.port))
        raw.sendall(b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\n")
        raw.close()
        for _ in range(2):  # clients in turn are served, promptly
            t0 = time.perf_counter()
            with WebsocketPolicyClient(port=server.port) as client:
                assert client.infer(observation())["actions"].shape == (40, 64)
            assert time.perf_counter() - t0 < 20
        slow.close()


# ------------------------------------------------------------------ GR00T ZeroMQ transport
def nested(obs: dict) -> dict:
    q = obs[S.STATE]
    groups, k = {}, 0
    for name, dim in (("left_leg", 6), ("right_leg", 6), ("waist", 3), ("left_arm", 7),
                      ("right_arm", 7), ("left_hand", 7), ("right_hand", 7),
                      ("projected_gravity", 3)):
        groups[name] = q[k:k + dim][None, None]
        k += dim
    devs = [d.name for d in jq_garment().devices]
    return {"video": {v: obs[S.IMAGE + v][None, None] for v in S.DEFAULT_VIEWS},
            "state": groups,
            "language": {"annotation.human.task_description": [[obs[S.PROMPT]]]},
            "tactile": {d: obs[S.TACTILE + d][None] for d in devs},
            "tactile_timestamps": {d: obs[S.TACTILE_TIMES + d][None] for d in devs},
            "tactile_baseline": {d: obs[S.TACTILE_BASELINE + d][None] for d in devs},
            "timestamp": 10.0}


def test_gr00t_zmq_endpoints_and_errors(service):
    server = Gr00tZmqServer(service, port=0, api_token="tok").start()
    try:
        client = Gr00tZmqClient(port=server.port, api_token="tok")
        assert client.ping()
        assert client.metadata["tactile_devices"] == {"torso": 256, "left_arm": 256,
                                                      "right_arm": 256}
        config = client.call("get_modality_config")
        assert config["action"]["delta_indices"] == list(range(40))
        assert config["tactile"]["modality_keys"] == ["torso", "left_arm", "right_arm"]
        obs = observation()
        service.reset()
        direct = service.infer(obs)["actions"]
        service.reset()
        action, info = client.call("get_action", {"observation": nested(obs)})
        assert info["policy_timing"]["infer_ms"] > 0
        assert action["motion_token"].shape == (1, 40, 64)
        # the server infers on its own thread, where a kernel may split its sums otherwise
        # (seen under pytest-xdist as 1e-7 differences): equal up to float rounding
        np.testing.assert_allclose(action["motion_token"][0], direct, rtol=0, atol=1e-5)
        assert client.infer(obs)["actions"].shape == (40, 64)  # the flat schema too
        with pytest.raises(RuntimeError, match="unknown endpoint"):
            client.call("fly")
        buf = io.BytesIO()
        np.save(buf, np.array([{"x": 1}], dtype=object), allow_pickle=True)
        client.socket.send(msgpack.packb({"endpoint": "get_action", "api_token": "tok",
                                          "data": {"observation": {
                                              "__ndarray_class__": True,
                                              "as_npy": buf.getvalue()}}}))
        reply = msgpack.unpackb(client.socket.recv())
        assert "allow_pickle" in reply["error"] or "pickle" in reply["error"].lower()
        with pytest.raises(RuntimeError, match="api_token"):
            Gr00tZmqClient(port=server.port, api_token="nope").ping()
        assert client.ping()  # still up
        client.close()
    finally:
        server.stop()
