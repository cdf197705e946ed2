"""The flow-matching head trained from scratch must learn to denoise, not only the mean.

Found in issue 14: with upstream's N(0, 0.02) projector init the stand-in's head, after the
benchmark's 3600 steps, had learnt the conditional mean of the action and almost nothing of the
noisy-action input (velocity slope ~0 along x_t, 16 sampled chunks for one observation spread
by 0.86-0.95 of the initial noise), so every chunk carried the sampling noise into the robot's
joints. These tests pin the remedy, `head.projector_init = "fan_in"`.
"""

import pytest
import torch
from conftest import make_batch, tiny_config

from univlat.config import ConfigError
from univlat.model.layers import CategorySpecificLinear
from univlat.model.policy import UniVLaTPolicy


def _velocity_slope(model: UniVLaTPolicy, batch: dict, t: float) -> float:
    """d<v, dx>/|dx|^2 along a random perturbation of x_t (ideal: -1/(1 - t))."""
    with torch.no_grad():
        pre = model._prefix(batch, model.device)
        head = model.action_head
        shape = (batch["state"].shape[0], model.cfg.head.action_horizon,
                 model.cfg.head.max_action_dim)
        g = torch.Generator().manual_seed(5)
        x, dx = torch.randn(shape, generator=g), 0.1 * torch.randn(shape, generator=g)
        bucket = head.time_bucket(torch.full((shape[0],), t))

        def v(x_):
            return head.run_trunk(x_, bucket, pre["prefix"], pre["vl"], pre["vlo"].mask,
                                  pre["vlo"].image_mask, pre["emb"])[0]

        return float(((v(x + dx) - v(x)) * dx).sum() / (dx * dx).sum())


def _train(init: str, steps: int = 300) -> tuple[UniVLaTPolicy, dict]:
    torch.manual_seed(0)
    cfg = tiny_config("no_tactile", **{"head.projector_init": init})
    model = UniVLaTPolicy(cfg)
    batch = make_batch(cfg, B=8)
    # a smooth action chunk per sample (a trajectory, as an expert's), fixed: learnable
    ramp = torch.linspace(-1, 1, cfg.head.action_horizon)[None, :, None]
    mix = torch.randn(cfg.state_dim, cfg.action_dim, generator=torch.Generator().manual_seed(1))
    batch["action"] = 0.5 * torch.tanh(ramp * batch["state"][:, None, :1]
                                       + (batch["state"] @ mix)[:, None, :] * 0.1)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=3e-4)
    for _ in range(steps):
        loss = model(batch)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    return model, batch


@pytest.mark.parametrize("init, in_dim, std", [("gr00t", 64, 0.02), ("fan_in", 64, 0.125)])
def test_projector_init_std(init, in_dim, std):
    torch.manual_seed(0)
    w = CategorySpecificLinear(2, in_dim, 256, init).W
    assert float(w.detach().std()) == pytest.approx(std, rel=0.05)


def test_a_head_trained_from_scratch_learns_the_noisy_action_path():
    model, batch = _train("fan_in")
    slope = _velocity_slope(model, batch, 0.1)
    assert slope < -0.5, f"velocity barely depends on x_t (slope {slope:.2f}, ideal -1.11)"
    # the same budget with upstream's 0.02 init learns much less of it
    weak, _ = _train("gr00t")
    assert _velocity_slope(weak, batch, 0.1) > slope + 0.3


def test_presets_train_their_heads_with_the_fan_in_init():
    from univlat.config import make_config

    for preset in ("tiny", "gr00t"):
        assert make_config(preset, "univlat").head.projector_init == "fan_in"


def test_projector_init_is_checked():
    with pytest.raises(ConfigError, match="projector_init"):
        tiny_config("no_tactile", **{"head.projector_init": "xavier"}).validate()


@pytest.mark.parametrize("init, std", [("gr00t", 0.02), ("fan_in", 1.0)])
def test_position_embedding_init_follows_the_projector_init(init, std):
    """Upstream's action heads draw the action tokens' position embedding from N(0, 0.02);
    `projector_init = "gr00t"` promises upstream's init, so it must too."""
    torch.manual_seed(0)
    cfg = tiny_config("no_tactile", **{"head.projector_init": init})
    weight = UniVLaTPolicy(cfg).action_head.position_embedding.weight
    assert float(weight.detach().std()) == pytest.approx(std, rel=0.1)
