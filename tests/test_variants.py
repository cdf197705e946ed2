"""Each variant of the paper builds exactly the modules it needs, and computes what it claims."""

from __future__ import annotations

import pytest
import torch
from conftest import make_batch, tiny_config

from univlat.config import VARIANTS, ConfigError
from univlat.model.policy import Policy, UniVLaTPolicy, build_policy

W, VL, VIS = 128, 128, 64  # tiny trunk width, VL width, toy visual latent width


def _build(variant: str, **kw) -> Policy:
    torch.manual_seed(0)
    return build_policy(tiny_config(variant), **kw)


def _predictor_in(model: UniVLaTPolicy) -> int:
    return next(iter(model.tactile_aux.predictors.heads.values()))[0].in_features


EXPECTED = {
    # variant: (tactile pathway, predicted modalities, predictor input, tactile teacher, proprio)
    "no_tactile": (False, (), None, False, False),
    "tactile_no_pred": (True, (), None, False, False),
    "tactile_pred": (True, ("tactile",), W, True, False),
    "univlat": (True, ("tactile", "proprio", "visual"), W, True, True),
    "multimodal_input_pred": (True, ("tactile", "proprio", "visual"), 2 * W + VL, True, True),
    "pre_dit_tactile_pred": (True, ("tactile", "proprio", "visual"), W, True, True),
    "delta_targets": (True, ("tactile", "proprio", "visual"), W, True, True),
    "diffusion_policy": (True, (), None, False, False),  # own encoder and U-Net: no aux
}


@pytest.mark.parametrize("variant", VARIANTS)
def test_variant_builds_the_right_modules(variant):
    has_tactile, modalities, ctx_dim, t_teacher, p_teacher = EXPECTED[variant]
    model = _build(variant)
    assert (model.tactile is not None) == has_tactile
    if not modalities:
        assert model.tactile_aux is None
    else:
        assert tuple(model.tactile_aux.predictors.heads) == modalities
        assert _predictor_in(model) == ctx_dim
        assert hasattr(model.tactile_aux, "tactile_target") == t_teacher
        assert hasattr(model.tactile_aux, "state_target") == p_teacher
        dims = {"tactile": W, "proprio": W, "visual": VIS}
        for m, head in model.tactile_aux.predictors.heads.items():
            assert head[-1].out_features == 4 * dims[m]
    out = model(make_batch(model.cfg))
    assert {k for k in out if k.startswith("loss_") and k.count("_") == 1} == \
        {"loss_action", *(f"loss_{m}" for m in modalities)}
    deployed = _build(variant, inference_only=True)
    assert deployed.tactile_aux is None
    assert deployed.predict_chunk(make_batch(model.cfg)).shape == (3, 40, 64)


def test_paper_loss_weights_per_variant():
    p = tiny_config("univlat").prediction
    assert (p.lambda_tactile, p.lambda_proprio, p.lambda_visual, p.beta, p.ema_decay) == \
        (0.05, 0.005, 0.005, 1.0, 0.99)
    p = tiny_config("tactile_pred").prediction
    assert (p.lambda_tactile, p.lambda_proprio, p.lambda_visual) == (0.05, 0.0, 0.0)


def test_total_loss_is_the_weighted_sum():
    model = _build("univlat")
    out = model(make_batch(model.cfg))
    expected = (out["loss_action"] + 0.05 * out["loss_tactile"] + 0.005 * out["loss_proprio"]
                + 0.005 * out["loss_visual"])
    torch.testing.assert_close(out["loss"], expected)
    for m in ("tactile", "proprio", "visual"):
        torch.testing.assert_close(out[f"loss_{m}"], out[f"loss_{m}_cos"] + out[f"loss_{m}_mag"])


def test_delta_targets_subtract_the_current_latent():
    model = _build("delta_targets")
    batch = make_batch(model.cfg)
    batch["tactile_future"] = batch["tactile"][:, -1:].repeat(1, 4, 1)  # nothing changes
    batch["state_future"] = batch["state"][:, None].repeat(1, 4, 1)
    pre = model._prefix(batch, torch.device("cpu"))
    targets = model._targets(batch, pre, torch.device("cpu"))
    torch.testing.assert_close(targets["tactile"], torch.zeros_like(targets["tactile"]))
    torch.testing.assert_close(targets["proprio"], torch.zeros_like(targets["proprio"]))
    absolute = _build("univlat")._targets(batch, pre, torch.device("cpu"))
    assert absolute["tactile"].norm() > 1.0


def test_latent_loss_matches_a_hand_computation():
    from univlat.model.predictive import latent_loss

    pred = torch.tensor([[[3.0, 4.0], [1.0, 0.0]]])  # (1, K=2, 2)
    target = torch.tensor([[[6.0, 8.0], [0.0, 1.0]]])
    valid = torch.tensor([[True, True]])
    out = latent_loss(pred, target, valid, beta=1.0)
    # k=1: cos = 1 -> 0; |5 - 10| = 5 -> SmoothL1 4.5.  k=2: cos = 0 -> 1; |1 - 1| -> 0
    torch.testing.assert_close(out["cos"], torch.tensor(0.5))
    torch.testing.assert_close(out["mag"], torch.tensor(2.25))
    torch.testing.assert_close(out["total"], torch.tensor(2.75))
    out = latent_loss(pred, target, torch.tensor([[False, True]]))
    torch.testing.assert_close(out["total"], torch.tensor(1.0))


def test_invalid_configurations_are_refused_with_the_key_named():
    with pytest.raises(ConfigError, match=r"num_layers=2 with head\.alternate_vl_attention"):
        tiny_config("univlat", **{"head.num_layers": 2})
    with pytest.raises(ConfigError, match=r"prediction\.ema_decay"):
        tiny_config("univlat", **{"prediction.ema_decay": 1.0})
    with pytest.raises(ConfigError, match=r"prediction\.context"):
        tiny_config("univlat", **{"prediction.context": "elsewhere"})
