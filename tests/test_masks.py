"""Masks are honoured: nothing padded or masked can change a loss or a prediction."""

from __future__ import annotations

import torch
from conftest import make_batch, seeded_loss, tiny_config

from univlat.model.policy import UniVLaTPolicy


def _model(variant: str = "univlat") -> UniVLaTPolicy:
    torch.manual_seed(0)
    return UniVLaTPolicy(tiny_config(variant)).eval()


def test_padded_action_steps_change_no_loss():
    model = _model()
    batch = make_batch(model.cfg)
    batch["action_is_pad"][:, 25:] = True
    ref = seeded_loss(model, batch, "loss_action")
    batch["action"][:, 25:] = 100.0
    assert seeded_loss(model, batch, "loss_action") == ref
    batch["action"][:, 3] += 1.0  # an unpadded step does change it
    assert seeded_loss(model, batch, "loss_action") != ref


def test_invalid_action_dimensions_change_no_loss():
    model = _model()
    batch = make_batch(model.cfg)
    batch["action_dim_mask"] = torch.ones(3, 64, dtype=torch.bool)
    batch["action_dim_mask"][:, 60:] = False
    ref = seeded_loss(model, batch, "loss_action")
    batch["action"][..., 60:] = -50.0
    assert seeded_loss(model, batch, "loss_action") == ref


def test_masked_view_changes_neither_loss_nor_chunk():
    model = _model()
    batch = make_batch(model.cfg)
    batch["image_mask"][:, 1] = False
    ref = seeded_loss(model, batch)
    chunk = model.predict_chunk(batch, generator=torch.Generator().manual_seed(3))
    batch["images"][:, 1] = torch.rand_like(batch["images"][:, 1])
    assert seeded_loss(model, batch) == ref
    torch.testing.assert_close(
        model.predict_chunk(batch, generator=torch.Generator().manual_seed(3)), chunk)
    batch["images"][:, 0] = torch.rand_like(batch["images"][:, 0])
    assert seeded_loss(model, batch) != ref


def test_padded_futures_change_no_latent_loss():
    model = _model()
    batch = make_batch(model.cfg)
    batch["future_is_pad"][:, 2:] = True
    refs = {k: seeded_loss(model, batch, k) for k in ("loss_tactile", "loss_proprio",
                                                      "loss_visual")}
    batch["tactile_future"][:, 2:] = 9.0
    batch["state_future"][:, 2:] = -9.0
    batch["visual_future_latent"][:, 2:] = 9.0
    for k, ref in refs.items():
        assert seeded_loss(model, batch, k) == ref, k


def test_padded_history_frames_change_nothing():
    model = _model()
    batch = make_batch(model.cfg)
    batch["tactile_history_is_pad"][:, :2] = True
    gen = lambda: torch.Generator().manual_seed(5)  # noqa: E731
    chunk = model.predict_chunk(batch, generator=gen())
    batch["tactile"][:, :2] = 7.0
    torch.testing.assert_close(model.predict_chunk(batch, generator=gen()), chunk)
    batch["tactile"][:, 3] += 0.5  # the current frame matters
    assert not torch.allclose(model.predict_chunk(batch, generator=gen()), chunk)


def test_no_tactile_policy_ignores_touch_entirely():
    model = _model("no_tactile")
    batch = make_batch(model.cfg)
    ref = seeded_loss(model, batch)
    batch["tactile"] = torch.rand_like(batch["tactile"]) * 5
    assert seeded_loss(model, batch) == ref
    del batch["tactile"]
    assert seeded_loss(model, batch) == ref


def test_missing_keys_and_non_finite_inputs_are_named():
    import pytest

    model = _model("univlat")
    batch = make_batch(model.cfg)
    del batch["tactile_future"], batch["images"]
    with pytest.raises(KeyError, match=r"needs \['images\|image_features', 'tactile_future'\]"):
        model(batch)
    batch = make_batch(model.cfg)
    batch["state"][0, 3] = float("nan")
    with pytest.raises(ValueError, match=r"batch\['state'\]: contains NaN"):
        model.predict_chunk(batch)
    with pytest.raises(ValueError, match=r"state: expected last dimension 46"):
        model.predict_chunk({**make_batch(model.cfg), "state": torch.zeros(3, 40)})
