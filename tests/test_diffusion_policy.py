"""The from-scratch Diffusion Policy baseline (variant `diffusion_policy`): config, shapes,
gradients, the DDPM schedule by hand, the sampler, checkpoints, and a LeRobot training run."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from conftest import make_batch, tiny_config

from univlat.config import ConfigError, PolicyConfig, make_config
from univlat.model.diffusion_policy import DiffusionPolicy
from univlat.model.diffusion_unet import ddim_timesteps, squared_cosine_alphas_cumprod
from univlat.model.policy import build_policy
from univlat.model.scratch_encoder import ScratchImageEncoder, crop_views
from univlat.train.checkpoint import load_policy, save_model_files

#: narrower still than the tiny preset, for the tests that take optimiser steps
SMALL = {"head.unet.down_dims": [64, 128], "head.unet.step_embed_dim": 32,
         "backbone.scratch_channels": [8, 16]}


def _policy(seed: int = 0, **overrides) -> DiffusionPolicy:
    torch.manual_seed(seed)
    return build_policy(tiny_config("diffusion_policy", **overrides))


def _batch(cfg: PolicyConfig, B: int = 3, seed: int = 0) -> dict:
    """The shared test batch with uint8 frames, as the LeRobot windows deliver them."""
    batch = make_batch(cfg, B=B, seed=seed)
    g = torch.Generator().manual_seed(seed)
    batch["images"] = torch.randint(0, 256, (B, 2, 3, 64, 64), generator=g, dtype=torch.uint8)
    return batch


def test_config_is_the_scratch_encoder_and_unet_with_no_predictors(tmp_path):
    cfg = make_config("tiny", "diffusion_policy")
    assert (cfg.backbone.kind, cfg.head.kind) == ("scratch", "unet_ddpm")
    assert cfg.prediction.modalities == () and cfg.use_tactile
    u = cfg.head.unet
    assert (u.train_steps, u.inference_steps, u.kernel_size, u.n_groups) == (100, 10, 5, 8)
    cfg.save(tmp_path / "config.json")
    again = PolicyConfig.load(tmp_path / "config.json")
    assert again == cfg
    assert json.loads((tmp_path / "config.json").read_text())["head"]["unet"]["train_steps"] == 100
    assert make_config("gr00t", "diffusion_policy").head.unet.down_dims == (256, 512, 1024)
    for variant in ("univlat", "no_tactile"):  # the flow variants are untouched
        flow = make_config("tiny", variant)
        assert (flow.backbone.kind, flow.head.kind) == ("embedded", "dit_flow")


def test_invalid_combinations_are_refused_with_the_key_named():
    with pytest.raises(ConfigError, match=r"backbone\.kind must be 'scratch', got 'embedded'"):
        make_config("tiny", "diffusion_policy", **{"backbone.kind": "embedded"})
    with pytest.raises(ConfigError, match=r"head\.kind='unet_ddpm' with variant 'univlat'"):
        make_config("tiny", "univlat", **{"head.kind": "unet_ddpm"})
    with pytest.raises(ConfigError, match=r"backbone\.kind='scratch' gives no VL tokens"):
        make_config("tiny", "univlat", **{"backbone.kind": "scratch"})
    with pytest.raises(ConfigError, match=r"no tactile-anchored predictors"):
        make_config("tiny", "diffusion_policy", **{"prediction.lambda_tactile": 0.05})
    with pytest.raises(ConfigError, match=r"action_horizon=42 must be divisible by 4"):
        make_config("tiny", "diffusion_policy", **{"head.action_horizon": 42})
    with pytest.raises(ConfigError, match=r"head\.unet\.inference_steps=101"):
        make_config("tiny", "diffusion_policy", **{"head.unet.inference_steps": 101})


def test_loss_chunk_shapes_and_gradients_reach_every_trainable_module():
    model = _policy()
    assert isinstance(model.backbone, ScratchImageEncoder) and model.tactile_aux is None
    params = dict(model.named_parameters())
    assert all(p.requires_grad for p in params.values())  # nothing frozen by mistake
    assert model.checkpoint_state_dict().keys() == model.state_dict().keys()
    batch = _batch(model.cfg)
    out = model(batch, monitors=True)
    assert out["loss"].ndim == 0 and torch.isfinite(out["loss"])
    out["loss"].backward()
    dead = [n for n, p in params.items() if p.grad is None or not bool(p.grad.abs().sum() > 0)]
    assert dead == []
    for prefix in ("backbone.views.0.", "backbone.views.1.", "action_head.unet.", "tactile.",
                   "state_encoder."):
        assert any(n.startswith(prefix) for n in params), prefix
    model.eval()
    chunk = model.predict_chunk(batch, generator=torch.Generator().manual_seed(0))
    assert chunk.shape == (3, 40, 64) and torch.isfinite(chunk).all()


def test_padded_steps_do_not_count_and_bad_batches_are_refused(monkeypatch):
    model = _policy()
    batch = _batch(model.cfg)
    batch["action_is_pad"][:, 20:] = True
    # with an identity "U-Net" (no mixing along time) a padded step's target cannot matter
    monkeypatch.setattr(model.action_head.unet, "forward", lambda x, t, c: x)
    torch.manual_seed(3)
    a = model(batch)["loss"]
    batch["action"][:, 20:] += 100.0
    torch.manual_seed(3)
    torch.testing.assert_close(model(batch)["loss"], a)
    batch["action"][:, :20] += 1.0
    torch.manual_seed(3)
    assert not torch.equal(model(batch)["loss"], a)
    with pytest.raises(ValueError, match="inpaint"):
        model.predict_chunk(batch, inpaint=(torch.zeros(3, 40, 64), torch.ones(3, 40)))
    cached = {k: v for k, v in batch.items() if k != "images"}
    cached["image_features"] = torch.zeros(3, 2, 4, 64)
    with pytest.raises(KeyError, match="needs raw 'images'"):
        model(cached)


def test_squared_cosine_schedule_by_hand():
    def f(t: float) -> float:
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    ac = squared_cosine_alphas_cumprod(100)
    assert ac.shape == (100,) and bool((ac[1:] < ac[:-1]).all())
    # the betas telescope: alpha-bar_t = f((t + 1) / N) / f(0) until the 0.999 cap (last step)
    for t in (0, 9, 49, 90, 98):
        assert float(ac[t]) == pytest.approx(f((t + 1) / 100) / f(0), rel=1e-9)
    assert float(ac[99]) == pytest.approx(f(0.99) / f(0) * (1 - 0.999), rel=1e-9)
    assert float(ac[0]) > 0.999 and float(ac[98]) < 1e-3  # from almost clean to almost noise
    assert ddim_timesteps(100, 10) == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
    assert ddim_timesteps(100, 4) == [75, 50, 25, 0]


def test_sampler_with_zero_noise_prediction_is_deterministic_and_exact(monkeypatch):
    model = _policy().eval()
    head = model.action_head
    monkeypatch.setattr(head.unet, "forward", lambda x, t, c: torch.zeros_like(x))
    batch = _batch(model.cfg)
    one = model.predict_chunk(batch, generator=torch.Generator().manual_seed(7))
    two = model.predict_chunk(batch, generator=torch.Generator().manual_seed(7))
    torch.testing.assert_close(one, two, rtol=0, atol=0)
    # eps = 0: x_prev = sqrt(a_prev / a_t) x, which telescopes to x_T / sqrt(alpha-bar_90)
    x_T = torch.randn(3, 40, 64, generator=torch.Generator().manual_seed(7))
    torch.testing.assert_close(one, x_T / head.alphas_cumprod[90].sqrt())
    other = model.predict_chunk(batch, generator=torch.Generator().manual_seed(8))
    assert not torch.equal(one, other)
    four = model.predict_chunk(batch, num_steps=4, generator=torch.Generator().manual_seed(7))
    torch.testing.assert_close(four, x_T / head.alphas_cumprod[75].sqrt())


def test_checkpoint_round_trip_gives_identical_predictions(tmp_path):
    model = _policy(seed=1).eval()
    batch = _batch(model.cfg)
    want = model.predict_chunk(batch, generator=torch.Generator().manual_seed(0))
    save_model_files(tmp_path, model, None)
    loaded, _ = load_policy(tmp_path)
    assert isinstance(loaded, DiffusionPolicy)
    got = loaded.predict_chunk(batch, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(got, want, rtol=0, atol=0)
    from safetensors.torch import load_file

    saved = load_file(str(tmp_path / "model.safetensors"))
    assert any(k.startswith("backbone.views.") for k in saved)  # the trained encoder is kept
    assert "action_head.alphas_cumprod" not in saved  # the schedule comes from the config


def test_a_few_steps_on_one_batch_lower_the_loss():
    model = _policy(**SMALL)
    batch = _batch(model.cfg, B=8)
    g = torch.Generator().manual_seed(0)  # a motion token held over each chunk
    batch["action"] = (torch.rand(8, 1, 64, generator=g) * 2 - 1).expand(8, 40, 64).clone()

    def loss() -> float:  # averaged over fixed noise draws, so the comparison is fair
        model.eval()
        with torch.no_grad():
            values = []
            for seed in range(6):
                torch.manual_seed(seed)
                values.append(float(model(batch)["loss"]))
        model.train()
        return sum(values) / len(values)

    before = loss()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    torch.manual_seed(0)
    for _ in range(40):
        opt.zero_grad()
        model(batch)["loss"].backward()
        opt.step()
    # the U-Net first settles on the noise scale (loss 1 = predicting zeros), then goes on down
    assert loss() < before - 0.1


def test_crops_are_random_in_training_and_centred_at_deployment():
    imgs = torch.arange(2 * 3 * 8 * 8, dtype=torch.float32).view(2, 3, 8, 8)
    torch.testing.assert_close(crop_views(imgs, 6, random=False), imgs[..., 1:7, 1:7])
    torch.manual_seed(0)
    crops = crop_views(imgs, 6, random=True)
    for n in range(2):  # each crop is a window of its own image
        top, left = divmod(int(crops[n, 0, 0, 0] - imgs[n, 0, 0, 0]), 8)
        torch.testing.assert_close(crops[n], imgs[n, :, top : top + 6, left : left + 6])


def test_lerobot_training_keeps_uint8_frames_and_the_checkpoint_serves(tmp_path):
    pytest.importorskip("pyarrow")
    pytest.importorskip("av")
    from univlat.data.report import episodes_to_lerobot
    from univlat.data.synthetic import make_backtap_episodes
    from univlat.data.windows import WindowDataset, collate_windows
    from univlat.model.backbone import build_backbone
    from univlat.model.inference import ChunkPredictor
    from univlat.tactile.layout import jq_garment
    from univlat.train.inputs import layout_overrides, lerobot_training_inputs
    from univlat.train.trainer import RunSettings, train_policy

    layout = jq_garment()
    root = tmp_path / "backtap"
    originals = make_backtap_episodes(2, seed=3, frames=60)
    episodes_to_lerobot(originals, root, layout, codec="libx264")
    cfg = make_config("tiny", "diffusion_policy", **{
        "optim.steps": 3, "optim.batch_size": 4, "optim.lr": 1e-3}, **layout_overrides(layout))
    encoder = build_backbone(cfg.backbone, cfg.head.backbone_embedding_dim)
    episodes, normalizer = lerobot_training_inputs([root], cfg, layout, encoder,
                                                   cache_dir=tmp_path / "cache", progress=False)
    # no features to cache for a trainable encoder: only the episodes' columns are on disk
    assert not list((tmp_path / "cache").glob("*.npy"))
    assert len(list((tmp_path / "cache" / "columns").glob("*.npy"))) == 2
    ep = episodes[0]
    assert ep.image_features is None and ep.images is None  # streamed, not held
    frames = ep.frames()  # in the deployment view transform
    assert frames.dtype == np.uint8 and frames.shape == (60, 2, 64, 64, 3)
    assert "image_transform" in normalizer.extras
    dataset = WindowDataset(episodes, history=cfg.tactile.history,
                            horizon=cfg.prediction.horizon, chunk=cfg.head.action_horizon,
                            normalizer=normalizer)
    batch = collate_windows([dataset[0], dataset[59]])
    assert batch["images"].dtype == torch.uint8 and batch["images"].shape == (2, 2, 3, 64, 64)
    run = RunSettings(out_dir=tmp_path / "run", log_every=1, save_every=3, progress=False,
                      tensorboard=False)
    _, last = train_policy(cfg, dataset, normalizer, run)
    assert math.isfinite(last["loss"]) and last["loss"] == last["loss_action"]
    predictor = ChunkPredictor.from_checkpoint(tmp_path / "run" / "checkpoint-0000003")
    assert predictor.policy.tactile is not None and predictor.transform is not None
    obs = {"instruction": "ignored", "state": ep.state[10], "tactile": ep.tactile[7:11],
           "images": originals[0].images[10]}  # raw views: the predictor transforms them
    chunk = predictor.predict([obs], generator=torch.Generator().manual_seed(0))
    assert chunk.shape == (1, 40, 64) and np.isfinite(chunk).all()
