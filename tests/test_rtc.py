"""Real-time chunking: the soft mask, and guidance pulling the frozen prefix onto the old plan."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import make_batch, tiny_config, write_tiny_checkpoint

from univlat.model.policy import UniVLaTPolicy
from univlat.model.rtc import guidance_scale, prefix_weights
from univlat.serve import schema as S


def test_prefix_weights_by_hand():
    w = prefix_weights(horizon=10, delay=2, execute=3)
    assert w[:2].tolist() == [1.0, 1.0] and w[7:].tolist() == [0.0, 0.0, 0.0]
    c = (7 - np.arange(2, 7)) / (7 - 2 + 1)  # ramp on [d, H - s)
    np.testing.assert_allclose(w[2:7], c * (np.exp(c) - 1) / (np.e - 1), rtol=1e-6)
    assert np.all(np.diff(w[2:7].numpy()) < 0)
    with pytest.raises(ValueError, match="delay"):
        prefix_weights(10, 8, 3)
    assert guidance_scale(0.0, 5.0) == 5.0 and guidance_scale(0.5, 5.0) == pytest.approx(2.0)


def test_guidance_pulls_the_prefix_toward_the_previous_plan_and_frees_the_tail():
    torch.manual_seed(0)
    cfg = tiny_config("univlat")
    model = UniVLaTPolicy(cfg, inference_only=True).eval()
    batch = make_batch(cfg, B=1)
    H, D = cfg.head.action_horizon, cfg.action_dim
    target = torch.full((1, H, D), 0.7)
    weights = prefix_weights(H, delay=10, execute=10)[None]

    def run(inpaint):
        return model.predict_chunk(batch, generator=torch.Generator().manual_seed(3),
                                   inpaint=inpaint)

    free, guided = run(None), run((target, weights))
    err_free = (free[0, :10] - 0.7).abs().mean()
    err_guided = (guided[0, :10] - 0.7).abs().mean()
    assert err_guided < 0.5 * err_free  # the frozen steps follow the plan
    # zero weights everywhere = no guidance at all, bit for bit
    torch.testing.assert_close(run((target, torch.zeros(1, H))), free, rtol=0, atol=0)


def test_server_rtc_keys_are_validated_and_used(tmp_path):
    from test_serve_server import observation

    from univlat.serve.service import PolicyService

    service = PolicyService.from_checkpoint(write_tiny_checkpoint(tmp_path / "ck"))
    obs = observation()
    service.reset()
    plain = service.infer(obs)["actions"]
    obs.update({S.RTC_PREV: np.full((40, 64), 0.2, np.float32), S.RTC_DELAY: 8,
                S.RTC_EXECUTE: 12})
    service.reset()
    guided = service.infer(obs)["actions"]
    assert np.abs(guided[:8] - 0.2).mean() < np.abs(plain[:8] - 0.2).mean()
    for key, value, match in ((S.RTC_PREV, np.zeros((39, 64)), "expected shape"),
                              (S.RTC_DELAY, 41, "integer in 0..40"),
                              (S.RTC_DELAY, 1.5, "integer"),
                              (S.RTC_EXECUTE, 35, "at most 40")):
        bad = dict(obs)
        bad[key] = value
        with pytest.raises(S.SchemaError, match=match):
            service.infer(bad)
