from __future__ import annotations

import re

import pytest
import torch
from conftest import make_batch, tiny_config

from univlat.config import make_config
from univlat.model.layers import Attention
from univlat.model.policy import UniVLaTPolicy
from univlat.model.tactile import SpatialTactileEncoder, TemporalTactileEncoder


def test_spatial_encoder_shapes_and_error():
    cfg = tiny_config()
    enc = SpatialTactileEncoder(cfg.tactile, 128)
    x = torch.rand(2, 4, cfg.tactile.feature_dim)
    assert enc(x).shape == (2, 4, 8, 128)
    assert enc(x[:, 0]).shape == (2, 8, 128)
    with pytest.raises(ValueError, match=r"expected last dimension 144"):
        enc(torch.rand(2, 4, 100))


def test_temporal_encoder_is_residual_on_the_current_frame():
    cfg = tiny_config()
    enc = TemporalTactileEncoder(cfg.tactile, 128)
    s = torch.randn(2, 4, 8, 128)
    assert enc(s).shape == (2, 8, 128)
    with torch.no_grad():
        enc.proj_out.weight.zero_()
        enc.proj_out.bias.zero_()
    torch.testing.assert_close(enc(s), s[:, -1])
    with pytest.raises(ValueError, match="expected 4 frames"):
        enc(torch.randn(2, 3, 8, 128))


def test_policy_forward_and_chunk_shapes(policy):
    cfg = policy.cfg
    batch = make_batch(cfg)
    out = policy(batch, monitors=True)
    for key in ("loss", "loss_action", "loss_tactile_cos", "loss_proprio_mag", "loss_visual",
                "monitor/context/rankme", "monitor/target_tactile/std"):
        assert key in out and torch.isfinite(out[key]), key
    chunk = policy.predict_chunk(batch)
    assert chunk.shape == (3, 40, 64)


def test_visual_targets_from_future_images_match_cached_latents():
    cfg = tiny_config()
    torch.manual_seed(0)
    model = UniVLaTPolicy(cfg)
    batch = make_batch(cfg, images_future=True)
    direct = model._future_visual_latents(batch, torch.device("cpu"))
    feats = model.backbone.encode_images(batch["images_future"].flatten(0, 1))
    expected = feats.mean(dim=2).mean(dim=1).view(3, 4, -1)  # patches, then views
    torch.testing.assert_close(direct, expected)


def test_attention_with_no_valid_key_returns_zero_not_nan():
    attn = Attention(16, 2, 8)
    x = torch.randn(2, 3, 16)
    mask = torch.tensor([[True, False, True], [False, False, False]])
    out = attn(x, key_mask=mask)
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out[1], attn.to_out[0].bias.expand(3, 16))


# Documented shapes of the released GR00T N1.7 action head (see shared/notes/checkpoints.md).
GR00T_SHAPES = {
    "action_head.model.timestep_encoder.timestep_embedder.linear_1.weight": (1536, 256),
    "action_head.model.timestep_encoder.timestep_embedder.linear_2.weight": (1536, 1536),
    "action_head.model.transformer_blocks.0.norm1.linear.weight": (3072, 1536),
    "action_head.model.transformer_blocks.0.attn1.to_q.weight": (1536, 1536),
    "action_head.model.transformer_blocks.0.attn1.to_k.weight": (1536, 2048),
    "action_head.model.transformer_blocks.1.attn1.to_k.weight": (1536, 1536),
    "action_head.model.transformer_blocks.1.attn1.to_out.0.weight": (1536, 1536),
    "action_head.model.transformer_blocks.0.ff.net.0.proj.weight": (6144, 1536),
    "action_head.model.transformer_blocks.0.ff.net.2.weight": (1536, 6144),
    "action_head.model.proj_out_1.weight": (3072, 1536),
    "action_head.model.proj_out_2.weight": (1024, 1536),
    "action_head.state_encoder.layer1.W": (32, 132, 1024),
    "action_head.state_encoder.layer2.W": (32, 1024, 1536),
    "action_head.action_encoder.W1.W": (32, 132, 1536),
    "action_head.action_encoder.W2.W": (32, 3072, 1536),
    "action_head.action_encoder.W3.b": (32, 1536),
    "action_head.action_decoder.layer1.W": (32, 1024, 1024),
    "action_head.action_decoder.layer2.W": (32, 1024, 132),
    "action_head.vlln.weight": (2048,),
    "action_head.vl_self_attention.transformer_blocks.3.norm3.weight": (2048,),
    "action_head.vl_self_attention.transformer_blocks.0.attn1.to_q.weight": (2048, 2048),
    "action_head.vl_self_attention.transformer_blocks.0.ff.net.0.proj.weight": (8192, 2048),
    "action_head.position_embedding.weight": (1024, 1536),
    # tactile pathway and predictors at the appendix widths
    "tactile.spatial.region_mlps.0.0.weight": (512, 48),
    "tactile.spatial.region_mlps.7.2.weight": (1536, 512),
    "tactile.temporal.proj_in.weight": (512, 1536),
    "tactile.temporal.proj_out.weight": (1536, 512),
    "tactile.temporal.layers.0.ff.net.0.proj.weight": (1024, 512),
    "tactile_aux.predictors.heads.tactile.0.weight": (512, 1024),
    "tactile_aux.predictors.heads.tactile.2.weight": (4 * 1536, 512),
    "tactile_aux.predictors.heads.proprio.2.weight": (4 * 1536, 512),
    "tactile_aux.predictors.heads.visual.2.weight": (4 * 2048, 512),
}


def test_gr00t_preset_matches_released_key_names_and_shapes():
    cfg = make_config("gr00t", "univlat", **{
        "backbone.kind": "toy", "backbone.toy_image_dim": 2048, "backbone.toy_text_dim": 8})
    with torch.device("meta"):
        model = UniVLaTPolicy(cfg)
    shapes = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    for key, shape in GR00T_SHAPES.items():
        assert shapes.get(key) == shape, (key, shapes.get(key))
    head = [k for k in shapes if k.startswith("action_head.")]
    # Non-affine LayerNorms of the DiT carry no keys in the release; none here either.
    assert not [k for k in head if re.search(r"model\.transformer_blocks\.\d+\.norm3|norm_out", k)]
    assert sum(k.startswith("action_head.model.transformer_blocks.") for k in head) == 32 * 14


#: lerobot/pi05_base's keys and shapes (as the file names them), a sample of each module
PI05_SHAPES = {
    "paligemma_with_expert.paligemma.model.vision_tower.vision_model.embeddings."
    "patch_embedding.weight": (1152, 3, 14, 14),
    "paligemma_with_expert.paligemma.model.vision_tower.vision_model.embeddings."
    "position_embedding.weight": (256, 1152),
    "paligemma_with_expert.paligemma.model.vision_tower.vision_model.encoder.layers.26."
    "mlp.fc1.weight": (4304, 1152),
    "paligemma_with_expert.paligemma.model.vision_tower.vision_model.post_layernorm.bias":
        (1152,),
    "paligemma_with_expert.paligemma.model.multi_modal_projector.linear.weight": (2048, 1152),
    "paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight": (257152, 2048),
    "paligemma_with_expert.paligemma.model.language_model.layers.17.self_attn.k_proj.weight":
        (256, 2048),
    "paligemma_with_expert.paligemma.model.language_model.layers.0.mlp.gate_proj.weight":
        (16384, 2048),
    "paligemma_with_expert.paligemma.model.language_model.norm.weight": (2048,),
    "paligemma_with_expert.gemma_expert.model.layers.17.self_attn.q_proj.weight": (2048, 1024),
    "paligemma_with_expert.gemma_expert.model.layers.0.self_attn.o_proj.weight": (1024, 2048),
    "paligemma_with_expert.gemma_expert.model.layers.3.mlp.down_proj.weight": (1024, 4096),
    "paligemma_with_expert.gemma_expert.model.layers.5.input_layernorm.dense.weight":
        (3072, 1024),
    "paligemma_with_expert.gemma_expert.model.norm.dense.bias": (3072,),
    "action_in_proj.weight": (1024, 32),
    "action_out_proj.weight": (32, 1024),
    "time_mlp_in.weight": (1024, 1024),
    "time_mlp_out.bias": (1024,),
}


def test_pi05_preset_matches_released_key_names_and_shapes():
    pytest.importorskip("transformers")
    from univlat.model.pi05.checkpoint import file_name
    from univlat.model.pi05.paligemma import PaliGemmaBackbone, build_paligemma, vision_prefix
    from univlat.model.pi05.policy import Pi05Policy

    cfg = make_config("pi05", "univlat", **{"head.max_action_dim": 32, "action_dim": 32,
                                             "state_dim": 32})
    with torch.device("meta"):
        vlm = build_paligemma(cfg.pi05)
        model = Pi05Policy(cfg, PaliGemmaBackbone(cfg.backbone, cfg.pi05, vlm))
    vision = vision_prefix(vlm)
    shapes = {file_name(k, vision): tuple(v.shape) for k, v in model.state_dict().items()}
    for key, shape in PI05_SHAPES.items():
        assert shapes.get(key) == shape, (key, shapes.get(key))
    released = [k for k in shapes if not k.startswith(("tactile.", "tactile_aux."))]
    # openpi's file has 812 too: one name of the tied embedding / LM head pair (here both),
    # plus the expert's unused LM head (not built here)
    assert len(released) == 812, len(released)
    assert "paligemma_with_expert.gemma_expert.lm_head.weight" not in shapes
    # the paper's pi0.5 adaptation: the expert's native 1024 throughout
    assert "tactile.temporal.proj_in.weight" not in shapes  # no projection at 1024
    assert shapes["tactile.spatial.region_mlps.0.2.weight"] == (1024, 512)
    assert shapes["tactile.temporal.layers.0.ff.net.0.proj.weight"] == (2048, 1024)
    assert shapes["tactile.state_encoder.2.weight"] == (1024, 1024)
    assert shapes["tactile_aux.predictors.heads.tactile.2.weight"] == (4 * 1024, 512)
    assert shapes["tactile_aux.predictors.heads.proprio.2.weight"] == (4 * 1024, 512)
    assert shapes["tactile_aux.predictors.heads.visual.2.weight"] == (4 * 2048, 512)
    assert cfg.head.num_inference_steps == 10 and cfg.optim.lr == 5e-5


def test_cross_attention_kv_cache_gives_the_same_velocity(policy):
    batch = make_batch(policy.cfg)
    pre = policy._prefix(batch, torch.device("cpu"))
    x = torch.randn(3, 40, 64)
    args = (pre["prefix"], pre["vl"], pre["vlo"].mask, pre["vlo"].image_mask, pre["emb"])
    cache: dict = {}
    for t in (0.0, 0.5):
        tt = policy.action_head.time_bucket(torch.full((3,), t))
        ref, _ = policy.action_head.run_trunk(x, tt, *args)
        cached, _ = policy.action_head.run_trunk(x, tt, *args, kv_cache=cache)
        torch.testing.assert_close(cached, ref)
    assert sorted(cache) == [0, 2]  # one entry per cross-attention block
