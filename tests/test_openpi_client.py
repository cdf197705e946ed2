"""openpi's own client (`openpi_client.websocket_client_policy`) drives a pi0.5-based Uni-VLaT
checkpoint as it drives openpi's servers: the metadata handshake, then observations out and
action chunks back, in its msgpack-numpy encoding.

openpi-client pins numpy < 2, so it is not a dependency: `.ci/run` installs it without its
dependencies into `.ci/openpi-client` (its websocket client needs only msgpack, numpy and
websockets, which we have), and this test reads it from there, or from the environment."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("transformers")
BESIDE = Path(__file__).resolve().parents[1] / ".ci" / "openpi-client"
if BESIDE.is_dir() and str(BESIDE) not in sys.path:
    sys.path.append(str(BESIDE))
openpi_client = pytest.importorskip("openpi_client.websocket_client_policy",
                                    reason=f"openpi-client is not installed (nor at {BESIDE})")


def test_openpi_client_drives_a_pi05_univlat_checkpoint(tmp_path):
    from univlat.cli import main
    from univlat.data.report import episodes_to_lerobot
    from univlat.data.synthetic import make_backtap_episodes
    from univlat.model.pi05.tiny import make_tiny_pi05
    from univlat.serve import fuzz
    from univlat.serve.service import PolicyService
    from univlat.serve.websocket_server import WebsocketPolicyServer
    from univlat.tactile.layout import jq_garment

    base = make_tiny_pi05(tmp_path / "pi05", "openpi")
    data = episodes_to_lerobot(make_backtap_episodes(2, seed=1, frames=60), tmp_path / "data",
                               jq_garment(), codec="libx264")
    assert main(["train", "--base", str(base), "--data", str(data), "--variant", "univlat",
                 "--steps", "1", "--batch-size", "2", "--save-every", "1", "--quiet",
                 "--no-tensorboard", "--no-visual-cache", "--out", str(tmp_path / "run")]) == 0
    assert main(["export", str(tmp_path / "run"), str(tmp_path / "deploy")]) == 0
    service = PolicyService.from_checkpoint(tmp_path / "deploy")
    with WebsocketPolicyServer(service, port=0) as server:
        client = openpi_client.WebsocketClientPolicy(host="127.0.0.1", port=server.port)
        meta = client.get_server_metadata()
        assert meta["action_horizon"] == 40 and meta["action_dim"] == 64
        assert meta["variant"] == "univlat"
        first = client.infer(fuzz.valid_observation(service.spec, seed=0))
        again = client.infer(fuzz.valid_observation(service.spec, seed=1))
    for out in (first, again):
        assert out["actions"].shape == (40, 64) and out["actions"].dtype == np.float32
        assert np.isfinite(out["actions"]).all()
