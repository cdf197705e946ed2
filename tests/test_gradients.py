"""The gradient contract of the paper's method section."""

from __future__ import annotations

import torch
from conftest import make_batch, tiny_config

from univlat.model.policy import UniVLaTPolicy


def _grad_norms(model: UniVLaTPolicy) -> dict[str, float]:
    return {n: (0.0 if p.grad is None else float(p.grad.abs().sum()))
            for n, p in model.named_parameters()}


def _reached(grads: dict[str, float], prefix: str) -> bool:
    return any(v > 0 for n, v in grads.items() if n.startswith(prefix))


def _backward(variant: str, key: str) -> tuple[UniVLaTPolicy, dict[str, float]]:
    torch.manual_seed(0)
    model = UniVLaTPolicy(tiny_config(variant))
    model.train()
    model(make_batch(model.cfg))[key].backward()
    return model, _grad_norms(model)


def test_action_loss_reaches_tactile_encoders_and_trunk():
    _, g = _backward("univlat", "loss_action")
    for prefix in ("tactile.spatial.region_mlps.", "tactile.spatial.queries",
                   "tactile.temporal.", "tactile.gate", "action_head.model.transformer_blocks.",
                   "action_head.state_encoder.", "action_head.action_decoder.",
                   "backbone.text_proj", "backbone.image_proj"):
        assert _reached(g, prefix), prefix
    assert not _reached(g, "tactile_aux.predictors.")


def test_each_predictive_loss_reaches_tactile_pathway_and_trunk_through_context():
    for key in ("loss_tactile", "loss_proprio", "loss_visual"):
        _, g = _backward("univlat", key)
        m = key.removeprefix("loss_")
        assert _reached(g, f"tactile_aux.predictors.heads.{m}."), key
        assert _reached(g, "tactile.spatial.region_mlps."), key
        assert _reached(g, "action_head.model.transformer_blocks."), key
        # c_t is read before the action decoder: the decoder gets nothing from this loss
        assert not _reached(g, "action_head.action_decoder."), key


def test_targets_and_frozen_backbone_receive_no_gradient():
    model, _ = _backward("univlat", "loss")
    for prefix in ("tactile_aux.tactile_target.", "tactile_aux.state_target.",
                   "backbone.text_encoder.", "backbone.image_encoder."):
        params = [p for n, p in model.named_parameters() if n.startswith(prefix)]
        assert params, prefix
        assert all(p.grad is None and not p.requires_grad for p in params), prefix
    assert all(not m.training for m in (model.backbone.text_encoder, model.backbone.image_encoder,
                                        model.tactile_aux.tactile_target.module))


def test_pre_dit_context_bypasses_the_trunk():
    _, g = _backward("pre_dit_tactile_pred", "loss_visual")
    assert _reached(g, "tactile.temporal.")
    assert not _reached(g, "action_head.model.transformer_blocks.")


def test_ema_moves_by_exactly_one_minus_decay():
    torch.manual_seed(0)
    model = UniVLaTPolicy(tiny_config("univlat"))
    decay = model.cfg.prediction.ema_decay
    online = dict(model.tactile.spatial.named_parameters())
    teacher = dict(model.tactile_aux.tactile_target.module.named_parameters())
    with torch.no_grad():
        for p in online.values():
            p.add_(1.0)  # the online encoder moved (as after an optimiser step)
    before = {n: p.clone() for n, p in teacher.items()}
    model.update_teachers()
    for n, p in teacher.items():
        expected = decay * before[n] + (1 - decay) * online[n]
        torch.testing.assert_close(p, expected)
        torch.testing.assert_close(p - before[n], (1 - decay) * (online[n] - before[n]))
    state_t = model.tactile_aux.state_target.module.layer1.W
    torch.testing.assert_close(state_t, model.action_head.state_encoder.layer1.W)  # unmoved online


def test_frozen_backbone_stays_in_eval_mode_after_train():
    torch.manual_seed(0)
    model = UniVLaTPolicy(tiny_config("univlat"))
    model.train()
    assert model.action_head.training
    assert not model.backbone.image_encoder.training
    assert not model.backbone.text_encoder.training
