"""pi0.5 for real, on tiny checkpoints in both released layouts (LeRobot's pi05_base, openpi's
PyTorch conversion): loading and its strictness, masks, adaRMS, the time convention, touch at
step 0, every variant, training, saving, reloading, serving."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("transformers")

from safetensors import safe_open
from safetensors.torch import load_file, save_file

from univlat.config import VARIANTS
from univlat.model.pi05.attention import attend, block_mask
from univlat.model.pi05.checkpoint import load_pi05, plan_load, save_pi05
from univlat.model.pi05.expert import AdaRMSNorm
from univlat.model.pi05.tiny import make_tiny_pi05
from univlat.model.release_io import CheckpointLayoutError

G1 = {"state_dim": 46, "action_dim": 64, "horizon": 40}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    return make_tiny_pi05(tmp_path_factory.mktemp("pi05") / "lerobot", "lerobot")


@pytest.fixture(scope="module")
def tiny_openpi(tmp_path_factory) -> Path:
    return make_tiny_pi05(tmp_path_factory.mktemp("pi05") / "openpi", "openpi")


def _copy(src: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "ckpt"
    shutil.copytree(src, dst)
    return dst


def _batch(B: int = 2, state_dim: int = 32, seed: int = 0, tactile: bool = False) -> dict:
    g = torch.Generator().manual_seed(seed)
    batch = {"instruction": ["walk forward", "hug the person in front of you"][:B],
             "state": torch.rand(B, state_dim, generator=g) * 2 - 1,
             "images": torch.randint(0, 256, (B, 2, 3, 64, 48), generator=g, dtype=torch.uint8)}
    if tactile:
        batch["tactile"] = torch.rand(B, 4, 144, generator=g)
    return batch


def _edit_file(ckpt: Path, edit) -> None:
    f = ckpt / "model.safetensors"
    state = load_file(str(f))
    edit(state)
    save_file(state, str(f))


# ------------------------------------------------------------------ loading, strictly
@pytest.mark.parametrize("layout", ["lerobot", "openpi"])
def test_both_layouts_load_the_same_weights(tiny, tiny_openpi, layout):
    ckpt = tiny if layout == "lerobot" else tiny_openpi
    policy, report, assets = load_pi05(ckpt, "no_tactile")
    other, _, _ = load_pi05(tiny_openpi if layout == "lerobot" else tiny, "no_tactile")
    a, b = policy.state_dict(), other.state_dict()
    assert set(a) == set(b) and all(torch.equal(a[k], b[k]) for k in a)
    assert report.widened == len(report.loaded)  # bf16 -> fp32 for training, exact
    assert "paligemma_with_expert.gemma_expert.lm_head.weight" in report.ignored
    assert assets.release.layout == layout and assets.normalizer is not None
    assert assets.normalizer.modes["state"] == "quantile_unclipped"
    assert not any(p.requires_grad for p in policy.backbone.parameters())  # the VLM frozen
    emb = policy.backbone.paligemma.model.language_model.embed_tokens.weight
    assert policy.backbone.paligemma.lm_head.weight is emb  # tied again after the load


def test_lerobot_model_prefix_is_accepted(tiny, tmp_path):
    ckpt = _copy(tiny, tmp_path)
    _edit_file(ckpt, lambda s: s.update({f"model.{k}": s.pop(k) for k in list(s)}))
    base, _, _ = load_pi05(tiny, "no_tactile")
    wrapped, _, _ = load_pi05(ckpt, "no_tactile")
    assert all(torch.equal(v, wrapped.state_dict()[k]) for k, v in base.state_dict().items())


@pytest.mark.parametrize("case", ["missing", "extra", "shape", "pi0"])
def test_a_wrong_file_is_an_error_naming_the_key(tiny, tmp_path, case):
    ckpt = _copy(tiny, tmp_path)
    key = "paligemma_with_expert.gemma_expert.model.layers.1.mlp.up_proj.weight"
    if case == "missing":
        _edit_file(ckpt, lambda s: s.pop(key))
        match = r"missing from the file.*layers\.1\.mlp\.up_proj"
    elif case == "extra":
        _edit_file(ckpt, lambda s: s.update({"state_proj.weight": torch.zeros(48, 32)}))
        match = r"does not have.*state_proj\.weight"
    elif case == "shape":
        _edit_file(ckpt, lambda s: s.update({key: torch.zeros(97, 48)}))
        match = r"up_proj\.weight: the file has shape \(97, 48\), config\.json gives \(96, 48\)"
    else:
        (ckpt / "config.json").write_text(json.dumps({"type": "pi0"}))
        match = "a pi0 checkpoint"
    with pytest.raises(CheckpointLayoutError, match=match):
        load_pi05(ckpt, "no_tactile")


def test_a_lossy_cast_is_refused(tmp_path):
    ckpt = make_tiny_pi05(tmp_path / "fp32", "lerobot", dtype=torch.float32)
    with pytest.raises(CheckpointLayoutError, match="lossy cast"):
        load_pi05(ckpt, "no_tactile", backbone_dtype="bfloat16")


def test_an_untied_lm_head_is_reported_unused(tiny, tmp_path):
    ckpt = _copy(tiny, tmp_path)
    lm = "paligemma_with_expert.paligemma.lm_head.weight"
    _edit_file(ckpt, lambda s: s.update({lm: s[lm] + 1}))
    _, report, _ = load_pi05(ckpt, "no_tactile")
    assert "untied in this file, and unused" in report.ignored[lm]


def test_the_g1_interface_reinitialises_only_the_action_projections(tiny):
    plan = plan_load(tiny, "univlat", **G1)
    reinit = {k for k, v in plan.ignored.items() if v.startswith("re-initialised")}
    assert reinit == {f"{m}.{p}" for m in ("action_in_proj", "action_out_proj")
                      for p in ("weight", "bias")}
    assert plan.cfg.head.action_horizon == 40 and plan.cfg.head.max_action_dim == 64
    assert {k.split(".")[0] for k in plan.new} == {"action_expert", "tactile", "tactile_aux"}
    policy, _, _ = load_pi05(tiny, "univlat", **G1)
    assert policy.action_expert.action_in_proj.weight.shape == (48, 64)
    released = load_file(str(tiny / "model.safetensors"))
    ours = policy.action_expert.time_mlp_in.weight  # loaded, unlike the projections
    assert torch.equal(ours, released["time_mlp_in.weight"].float())


def test_a_missing_tokenizer_says_what_to_download(tiny, tmp_path):
    ckpt = _copy(tiny, tmp_path)
    shutil.rmtree(ckpt / "tokenizer")
    from univlat.model.hub import ModelNotFoundError

    with pytest.raises(ModelNotFoundError, match="hf download google/paligemma-3b-pt-224"):
        load_pi05(ckpt, "no_tactile", download=False)


# ------------------------------------------------------------------ attention and norms
def test_block_masks_say_who_attends_to_whom():
    """Prefix [img, img, txt, pad] (one block), suffix [act, act, touch] (one new block)."""
    pad = torch.tensor([[1, 1, 1, 0, 1, 1, 1]], dtype=torch.bool)
    blocks = torch.tensor([[0, 0, 0, 0, 1, 0, 0]])
    m = block_mask(pad, blocks)[0].int().tolist()
    assert m == [[1, 1, 1, 0, 0, 0, 0],  # prefix: itself, never the pad or the suffix
                 [1, 1, 1, 0, 0, 0, 0],
                 [1, 1, 1, 0, 0, 0, 0],
                 [0, 0, 0, 0, 0, 0, 0],  # the pad attends to nothing, nothing attends to it
                 [1, 1, 1, 0, 1, 1, 1],  # suffix: the real prefix and the whole suffix
                 [1, 1, 1, 0, 1, 1, 1],
                 [1, 1, 1, 0, 1, 1, 1]]


def test_a_key_weight_of_zero_removes_the_key_exactly():
    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(1, 2, 3, 4, generator=g) for _ in range(3))
    allowed = torch.ones(1, 3, 3, dtype=torch.bool)
    w = torch.tensor([[1.0, 1.0, 0.0]])
    gated = attend(q, k, v, allowed, w)
    without = attend(q, k[:, :, :2], v[:, :, :2], allowed[:, :, :2])
    torch.testing.assert_close(gated, without, rtol=1e-6, atol=1e-7)


def test_adarms_matches_a_hand_computation():
    norm = AdaRMSNorm(4, 3, eps=1e-6)
    with torch.no_grad():
        norm.dense.weight.copy_(torch.arange(36.0).view(12, 3) / 100)
        norm.dense.bias.copy_(torch.linspace(-1, 1, 12))
    x = torch.tensor([[[1.0, -2.0, 3.0, 0.5]]])
    cond = torch.tensor([[0.3, -0.1, 0.7]])
    out, gate = norm(x, cond)
    mod = cond @ norm.dense.weight.T + norm.dense.bias  # (1, 12)
    scale, shift, g = mod[0, :4], mod[0, 4:8], mod[0, 8:]
    rms = np.sqrt(np.mean(np.square([1.0, -2.0, 3.0, 0.5])) + 1e-6)
    want = x[0, 0] / float(rms) * (1 + scale) + shift
    torch.testing.assert_close(out[0, 0], want, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(gate[0, 0], g)
    fresh = AdaRMSNorm(4, 3)
    assert torch.count_nonzero(fresh.dense.weight) == 0  # a plain RMSNorm at initialisation


def test_time_runs_from_noise_at_one_to_actions_at_zero(tiny, monkeypatch):
    """With a constant velocity v the 10 Euler steps from the noise give noise - v, and
    training mixes x_t = t * noise + (1 - t) * actions with the target noise - actions."""
    policy, _, _ = load_pi05(tiny, "no_tactile", inference_only=True)
    v = torch.full((2, 50, 32), 0.25)
    seen = []

    def constant(pre, x_t, t):
        seen.append(float(t[0]))
        return v, None

    monkeypatch.setattr(policy, "_velocity", constant)
    noise = torch.randn(2, 50, 32)
    out = policy.predict_chunk(_batch(), noise=noise)
    torch.testing.assert_close(out, noise - v)
    assert seen == pytest.approx([1.0 - i / 10 for i in range(10)])
    captured = {}

    def record(pre, x_t, t):
        captured["x_t"], captured["t"] = x_t, t
        return torch.zeros_like(x_t), None

    monkeypatch.setattr(policy, "_velocity", record)
    action = torch.rand(2, 50, 32)
    t = torch.tensor([1.0, 0.25])
    out = policy({**_batch(), "action": action}, noise=noise, time=t)
    torch.testing.assert_close(captured["x_t"][0], noise[0])  # t = 1: pure noise
    torch.testing.assert_close(captured["x_t"][1], 0.25 * noise[1] + 0.75 * action[1])
    torch.testing.assert_close(out["loss_action"], ((noise - action) ** 2).mean())


def test_training_times_follow_the_beta_schedule(tiny):
    policy, _, _ = load_pi05(tiny, "no_tactile", inference_only=True)
    torch.manual_seed(0)
    t = policy.sample_time(20000, torch.device("cpu"))
    assert float(t.min()) >= 0.001 and float(t.max()) <= 1.0
    # Beta(1.5, 1) * 0.999 + 0.001 has mean 0.6 * 0.999 + 0.001
    assert abs(float(t.mean()) - (0.6 * 0.999 + 0.001)) < 0.01


def test_padded_prompt_tokens_change_nothing(tiny):
    policy, _, _ = load_pi05(tiny, "no_tactile", inference_only=True)
    batch = _batch(B=1)
    proc = policy.backbone.processor(batch["instruction"], batch["state"], batch["images"])
    pad_at = int(proc["attention_mask"][0].sum())
    noise = torch.randn(1, 50, 32)
    a = policy.predict_chunk(proc | {"state": batch["state"]}, noise=noise)
    proc["input_ids"][0, pad_at:] = 7  # garbage where the mask says padding
    b = policy.predict_chunk(proc | {"state": batch["state"]}, noise=noise)
    torch.testing.assert_close(a, b, rtol=0, atol=1e-6)


# ------------------------------------------------------------------ touch and the variants
def test_the_gate_preserves_the_loaded_policy_at_step_0(tiny):
    base, _, _ = load_pi05(tiny, "no_tactile", inference_only=True)
    touch, _, _ = load_pi05(tiny, "univlat", inference_only=True, state_dim=32,
                            overrides={"tactile.gate_init": 0.1})
    batch = _batch(tactile=True)
    noise = torch.randn(2, 50, 32)
    a0 = base.predict_chunk(batch, noise=noise)
    a1 = touch.eval().predict_chunk(batch, noise=noise)
    rel = float((a1 - a0).norm() / a0.norm())
    assert 0 < rel < 5e-2, rel  # the tokens are in, the behaviour is kept
    with torch.no_grad():
        touch.tactile.gate.zero_()
    a2 = touch.predict_chunk(batch, noise=noise)
    torch.testing.assert_close(a2, a0, rtol=0, atol=1e-5)  # gate 0: pi0.5 as released


@pytest.mark.parametrize("variant", [v for v in VARIANTS if v != "diffusion_policy"])
def test_every_variant_trains_on_pi05(tiny, variant):
    policy, _, _ = load_pi05(tiny, variant, **G1)
    batch = _batch(state_dim=46, tactile=True)
    batch.update(action=torch.rand(2, 40, 64) * 2 - 1, tactile_future=torch.rand(2, 4, 144),
                 state_future=torch.rand(2, 4, 46), visual_future_latent=torch.randn(2, 4, 64))
    out = policy.train()(batch)
    out["loss"].backward()
    grads = {n for n, p in policy.named_parameters() if p.grad is not None}
    assert not any(n.startswith("backbone.") for n in grads)  # the VLM is frozen
    assert any(n.startswith("action_expert.gemma_expert.") for n in grads)
    if variant != "no_tactile":
        assert "tactile.gate" in grads and any(n.startswith("tactile.spatial.") for n in grads)
    if policy.tactile_aux is not None:
        assert any(n.startswith("tactile_aux.predictors.") for n in grads)
        assert not any(".tactile_target." in n or ".state_target." in n for n in grads)
        assert {k.removeprefix("loss_") for k in out if k.count("_") == 1} >= set(
            policy.cfg.prediction.modalities)
    chunk = policy.eval().predict_chunk(batch)
    assert chunk.shape == (2, 40, 64) and torch.isfinite(chunk).all()


def test_the_proprio_teacher_follows_the_proprio_token_encoder(tiny):
    policy, _, _ = load_pi05(tiny, "univlat", **G1)
    online = policy.tactile.state_encoder
    teacher = policy.tactile_aux.state_target.module
    assert all(torch.equal(a, b) for a, b in zip(online.parameters(), teacher.parameters(),
                                                 strict=True))
    with torch.no_grad():
        for p in online.parameters():
            p.add_(1.0)
    policy.update_teachers()
    delta = [float((t - (o - 1.0)).detach().abs().max()) for t, o in
             zip(teacher.parameters(), online.parameters(), strict=True)]
    assert max(delta) == pytest.approx(0.01, rel=1e-3)  # (1 - 0.99) of the step


# ------------------------------------------------------------------ save, reload, serve
def test_a_fine_tune_saves_in_the_released_layout_and_reloads(tiny, tmp_path):
    policy, _, assets = load_pi05(tiny, "univlat", **G1)
    policy.camera_views = ("ego_view_left", "ego_view_right")
    save_pi05(tmp_path / "ft", policy, assets.normalizer)
    cfg = json.loads((tmp_path / "ft" / "config.json").read_text())
    assert cfg["type"] == "pi05" and cfg["chunk_size"] == 40 and cfg["max_action_dim"] == 64
    assert cfg["univlat"]["views"] == ["ego_view_left", "ego_view_right"]
    with safe_open(str(tmp_path / "ft" / "model.safetensors"), framework="pt") as fh:
        keys = set(fh.keys())
        dtype = fh.get_slice("paligemma_with_expert.paligemma.model.multi_modal_projector."
                             "linear.weight").get_dtype()
    assert dtype == "BF16"  # the frozen VLM back in its stored dtype
    assert "paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight" in keys
    assert any(k.startswith("tactile.") for k in keys)
    assert any(k.startswith("tactile_aux.") for k in keys)
    again, report, _ = load_pi05(tmp_path / "ft")
    assert again.cfg.variant == "univlat" and report.new == []
    assert again.camera_views == ("ego_view_left", "ego_view_right")
    a, b = policy.state_dict(), again.state_dict()
    assert all(torch.equal(a[k].float(), b[k].float()) for k in a)


def test_train_with_base_then_serve(tiny_openpi, tmp_path):
    """The whole path on openpi's layout: `univlat train --base` on a LeRobot dataset with
    skin, resume, export, serve over the openpi websocket protocol."""
    from univlat.cli import main
    from univlat.data.report import episodes_to_lerobot
    from univlat.data.synthetic import make_backtap_episodes
    from univlat.serve import fuzz
    from univlat.serve.client import WebsocketPolicyClient
    from univlat.serve.service import PolicyService
    from univlat.serve.websocket_server import WebsocketPolicyServer
    from univlat.tactile.layout import jq_garment

    data = episodes_to_lerobot(make_backtap_episodes(2, seed=1, frames=60), tmp_path / "data",
                               jq_garment(), codec="libx264")
    run = tmp_path / "run"
    args = ["train", "--base", str(tiny_openpi), "--data", str(data), "--variant", "univlat",
            "--batch-size", "2", "--save-every", "2", "--quiet", "--no-tensorboard",
            "--no-visual-cache", "--out", str(run)]
    assert main([*args, "--steps", "2"]) == 0
    assert main([*args, "--steps", "3", "--resume"]) == 0
    assert main(["export", str(run), str(tmp_path / "deploy")]) == 0
    service = PolicyService.from_checkpoint(tmp_path / "deploy")
    assert service.spec.views == ("ego_view_left", "ego_view_right")
    obs = fuzz.valid_observation(service.spec)
    with WebsocketPolicyServer(service, port=0) as server, \
            WebsocketPolicyClient(port=server.port) as client:
        out = client.infer(obs)
    assert out["actions"].shape == (40, 64) and np.isfinite(out["actions"]).all()
