"""A GR00T N1.7 checkpoint in the released layout, loaded whole and strictly, fine-tuned with
touch, saved in the same layout, served: on tiny checkpoints this suite writes itself."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

pytest.importorskip("transformers")
pytest.importorskip("cv2")

from univlat.model.gr00t.checkpoint import (
    CheckpointLayoutError,
    load_gr00t,
    read_headers,
    save_gr00t,
)
from univlat.model.gr00t.tiny import make_tiny_gr00t


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    return make_tiny_gr00t(tmp_path_factory.mktemp("gr00t") / "base")


def _copy(tiny: Path, tmp_path: Path) -> Path:
    out = tmp_path / "ckpt"
    shutil.copytree(tiny, out)
    return out


def _stored(path: Path) -> dict[str, torch.Tensor]:
    out = {}
    for f in sorted(path.glob("*.safetensors")):
        out.update(load_file(str(f)))
    return out


def _batch(B: int = 2, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    return {"instruction": ["walk forward when touched on the back"] * B,
            "images": torch.from_numpy(rng.integers(0, 255, (B, 2, 3, 64, 64), dtype=np.uint8)),
            "state": torch.from_numpy(rng.normal(size=(B, 46)).astype(np.float32)),
            "tactile": torch.from_numpy(rng.uniform(0, 3, (B, 4, 144)).astype(np.float32))}


# ------------------------------------------------------------------ loading whole, strictly
def test_every_released_tensor_loads_bitwise(tiny):
    policy, report, assets = load_gr00t(tiny, "no_tactile")
    stored = _stored(tiny)
    assert set(report.loaded) | set(report.ignored) == set(stored)
    assert report.ignored == {"backbone.model.lm_head.weight":
                              "the unused LM head, tied to the token embedding (checked equal)"}
    assert report.new == [] and report.widened == len(report.loaded)  # bf16 -> fp32, exactly
    ours = policy.state_dict()
    for name in report.loaded:
        assert ours[name].dtype == torch.float32
        assert torch.equal(ours[name].to(torch.bfloat16), stored[name]), name
    assert policy.cfg.head.embodiment_id == 11 and assets.embodiment_id == 11
    assert policy.cfg.backbone.select_layer == 2 and policy.cfg.head.num_layers == 4
    assert policy.backbone.model.lm_head.weight is (
        policy.backbone.model.model.language_model.embed_tokens.weight)
    assert not any(p.requires_grad for p in policy.backbone.parameters())


def test_only_our_modules_keep_their_initialisation(tiny):
    policy, report, _ = load_gr00t(tiny, "univlat")
    assert report.new and all(k.startswith(("tactile.", "tactile_aux.")) for k in report.new)
    assert set(report.new) | set(report.loaded) == {
        k for k in policy.state_dict() if k != "backbone.model.lm_head.weight"}
    # the proprio EMA teacher starts as the released state encoder
    teacher = policy.tactile_aux.state_target.module.layer1.W
    assert torch.equal(teacher, policy.action_head.state_encoder.layer1.W)


def _rewrite(path: Path, edit) -> None:
    """Apply `edit(dict)` to the tensors of every shard of `path`, keeping the index."""
    index = json.loads((path / "model.safetensors.index.json").read_text())
    files = sorted(set(index["weight_map"].values()))
    state = {}
    for f in files:
        state.update(load_file(str(path / f)))
    state = edit(state)
    for f in files:
        (path / f).unlink()
    save_file(state, str(path / files[0]))
    index["weight_map"] = dict.fromkeys(state, files[0])
    (path / "model.safetensors.index.json").write_text(json.dumps(index))


@pytest.mark.parametrize(("edit", "match"), [
    (lambda s: {k: v for k, v in s.items() if k != "action_head.model.proj_out_2.bias"},
     r"missing from the file, e\.g\. \['action_head\.model\.proj_out_2\.bias'\]"),
    (lambda s: {**s, "action_head.extra.weight": torch.zeros(3)},
     r"the model does not have, e\.g\. \['action_head\.extra\.weight'\]"),
    (lambda s: {**s, "action_head.vlln.weight": torch.ones(64, dtype=torch.bfloat16)},
     r"action_head\.vlln\.weight: the file has shape \(64,\), config\.json gives \(128,\)"),
    (lambda s: {**s, "backbone.model.lm_head.weight":
                s["backbone.model.lm_head.weight"] + 1},
     r"lm_head\.weight: differs from .*embed_tokens"),
    (lambda s: {k.replace("language_model.layers.1.", "language_model.layers.7."): v
                for k, v in s.items()},  # a layer the config does not keep
     r"the model does not have, e\.g\. \['backbone\.model\.model\.language_model\.layers\.7\."),
])
def test_a_missing_extra_or_misshaped_key_is_an_error_naming_it(tiny, tmp_path, edit, match):
    ckpt = _copy(tiny, tmp_path)
    _rewrite(ckpt, edit)
    with pytest.raises(CheckpointLayoutError, match=match):
        load_gr00t(ckpt, "no_tactile")


def test_lerobots_wrapper_prefix_is_accepted(tiny, tmp_path):
    ckpt = _copy(tiny, tmp_path)
    _rewrite(ckpt, lambda s: {f"_groot_model.{k}": v for k, v in s.items()})
    policy, report, _ = load_gr00t(ckpt, "no_tactile")
    ref, _, _ = load_gr00t(tiny, "no_tactile")
    assert len(report.loaded) == 212
    for k, v in ref.action_head.state_dict().items():
        assert torch.equal(policy.action_head.state_dict()[k], v)


def test_no_lossy_cast(tiny, tmp_path):
    ckpt = _copy(tiny, tmp_path)
    _rewrite(ckpt, lambda s: {k: v.float() for k, v in s.items()})  # an fp32 checkpoint
    with pytest.raises(CheckpointLayoutError, match="a lossy cast"):
        load_gr00t(ckpt, "no_tactile", backbone_dtype="bfloat16")
    _, report, _ = load_gr00t(ckpt, "no_tactile", backbone_dtype="float32")
    assert report.widened == 0


def test_the_model_is_built_from_config_json_never_from_defaults(tiny, tmp_path):
    ckpt = _copy(tiny, tmp_path)
    cfg = json.loads((ckpt / "config.json").read_text())
    cfg["diffusion_model_cfg"]["num_layers"] = 6  # the file has 4
    (ckpt / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointLayoutError,
                       match=r"missing from the file.*transformer_blocks\.4"):
        load_gr00t(ckpt, "no_tactile")


def test_a_missing_model_name_says_what_to_download(tiny, tmp_path):
    ckpt = _copy(tiny, tmp_path)
    cfg = json.loads((ckpt / "config.json").read_text())
    cfg["model_name"] = "nvidia/not-in-this-cache"
    (ckpt / "config.json").write_text(json.dumps(cfg))
    from univlat.model.hub import ModelNotFoundError

    with pytest.raises(ModelNotFoundError, match="hf download nvidia/not-in-this"):
        load_gr00t(ckpt, "no_tactile", download=False)


def test_headers_only_are_read_for_the_layout(tiny):
    headers = read_headers(tiny)
    assert len(headers) == 213 and {h.dtype for h in headers.values()} == {torch.bfloat16}
    assert headers["action_head.state_encoder.layer1.W"].shape == (32, 132, 64)


# ------------------------------------------------------------------ step 0 and fine-tuning
def test_the_small_gate_preserves_the_loaded_policy_at_step_0(tiny):
    base, _, _ = load_gr00t(tiny, "no_tactile", inference_only=True)
    torch.manual_seed(0)
    touch, _, _ = load_gr00t(tiny, "univlat", inference_only=True,
                             overrides={"tactile.gate_init": 0.1})
    batch = _batch()
    a0 = base.eval().predict_chunk(batch, generator=torch.Generator().manual_seed(1))
    a1 = touch.eval().predict_chunk(batch, generator=torch.Generator().manual_seed(1))
    rel = float((a1 - a0).norm() / a0.norm())
    assert 0 < rel < 1e-2, rel  # the tokens are in, and the behaviour is kept to < 1 %


def test_save_in_the_released_layout_and_reload_bitwise(tiny, tmp_path):
    policy, _, _ = load_gr00t(tiny, "univlat")
    with torch.no_grad():
        policy.action_head.model.proj_out_2.bias.add_(0.5)  # as a fine-tune would change it
        policy.tactile.gate.fill_(0.3)
    out = tmp_path / "fine"
    out.mkdir()
    save_gr00t(out, policy, None)
    again, report, _ = load_gr00t(out)
    assert again.cfg.variant == "univlat" and report.new == []
    a, b = policy.state_dict(), again.state_dict()
    assert set(a) == set(b)
    for k in a:
        assert torch.equal(a[k], b[k]), k
    stored = read_headers(out)
    assert stored["backbone.model.model.visual.patch_embed.proj.weight"].dtype == torch.bfloat16
    assert stored["action_head.model.proj_out_2.bias"].dtype == torch.float32  # trained: fp32
    batch = _batch()
    policy.eval()
    again.eval()
    torch.testing.assert_close(
        policy.predict_chunk(batch, generator=torch.Generator().manual_seed(2)),
        again.predict_chunk(batch, generator=torch.Generator().manual_seed(2)))


def test_a_no_tactile_fine_tune_holds_exactly_the_released_keys(tiny, tmp_path):
    policy, _, _ = load_gr00t(tiny, "no_tactile")
    out = tmp_path / "nt"
    out.mkdir()
    save_gr00t(out, policy, None, inference_only=True)
    released = set(read_headers(tiny)) - {"backbone.model.lm_head.weight"}
    assert set(read_headers(out)) == released
    cfg = json.loads((out / "config.json").read_text())
    base = json.loads((tiny / "config.json").read_text())
    assert {k: cfg[k] for k in base} == base  # upstream's fields unchanged; ours beside


def test_train_with_base_on_a_lerobot_dataset_with_skin_then_serve(tiny, tmp_path):
    """The whole path: `univlat train --base` a few steps on a recorded dataset with skin, the
    checkpoint in the released layout, served over the websocket and the GR00T endpoints."""
    from univlat.cli import main
    from univlat.data.report import episodes_to_lerobot
    from univlat.data.synthetic import make_backtap_episodes
    from univlat.serve import fuzz
    from univlat.serve.client import WebsocketPolicyClient
    from univlat.serve.gr00t_zmq import Gr00tZmqClient, Gr00tZmqServer
    from univlat.serve.service import PolicyService
    from univlat.serve.websocket_server import WebsocketPolicyServer
    from univlat.tactile.layout import jq_garment

    data = episodes_to_lerobot(make_backtap_episodes(2, seed=1, frames=60), tmp_path / "data",
                               jq_garment(), codec="libx264")
    run = tmp_path / "run"
    assert main(["train", "--base", str(tiny), "--data", str(data), "--variant", "univlat",
                 "--steps", "2", "--batch-size", "2", "--save-every", "2", "--quiet",
                 "--no-tensorboard", "--no-visual-cache", "--out", str(run)]) == 0
    ckpt = run / "checkpoint-0000002"
    cfg = json.loads((ckpt / "config.json").read_text())
    assert cfg["model_type"] == "Gr00tN1d7" and cfg["univlat"]["variant"] == "univlat"
    stats = json.loads((ckpt / "statistics.json").read_text())["unitree_g1_sonic"]
    assert len(stats["state"]["left_leg"]["q01"]) == 6  # our dataset's statistics, by group
    with safe_open(str(ckpt / "model.safetensors"), framework="pt") as fh:
        keys = set(fh.keys())
    assert any(k.startswith("tactile.") for k in keys)
    assert any(k.startswith("tactile_aux.") for k in keys)  # a training checkpoint keeps them
    service = PolicyService.from_checkpoint(ckpt)
    assert service.spec.views == ("ego_view_left", "ego_view_right")  # the modality config's
    obs = fuzz.valid_observation(service.spec)
    with WebsocketPolicyServer(service, port=0) as server, \
            WebsocketPolicyClient(port=server.port) as client:
        out = client.infer(obs)
        assert out["actions"].shape == (40, 64) and np.isfinite(out["actions"]).all()
    zmq_server = Gr00tZmqServer(service, port=0).start()
    try:
        zc = Gr00tZmqClient(port=zmq_server.port)
        config = zc.call("get_modality_config")
        assert config["state"]["modality_keys"][:2] == ["left_leg", "right_leg"]
        assert config["action"]["modality_keys"] == ["motion_token"]
        assert zc.infer(obs)["actions"].shape == (40, 64)
        zc.close()
    finally:
        zmq_server.stop()


def test_train_with_base_refuses_a_dataset_without_the_checkpoints_cameras(tiny, tmp_path,
                                                                          capsys):
    from univlat.cli import main
    from univlat.data.report import episodes_to_lerobot
    from univlat.data.synthetic import make_backtap_episodes
    from univlat.tactile.layout import jq_garment

    ckpt = _copy(tiny, tmp_path)
    proc = json.loads((ckpt / "processor_config.json").read_text())
    proc["processor_kwargs"]["modality_configs"]["unitree_g1_sonic"]["video"][
        "modality_keys"] = ["ego_view"]
    (ckpt / "processor_config.json").write_text(json.dumps(proc))
    data = episodes_to_lerobot(make_backtap_episodes(1, seed=1, frames=30), tmp_path / "data",
                               jq_garment(), codec="libx264")
    assert main(["train", "--base", str(ckpt), "--data", str(data), "--steps", "1", "--quiet",
                 "--no-tensorboard", "--out", str(tmp_path / "run")]) != 0
    err = capsys.readouterr().err
    assert "camera view 'ego_view' missing" in err and "ego_view_left" in err
    assert not (tmp_path / "run").exists()  # refused before the weights load or a run starts


@pytest.mark.slow
def test_one_simulated_episode_with_a_gr00t_checkpoint(tiny, tmp_path):
    from univlat.cli import main

    assert main(["sim", "eval", "--policy", str(tiny), "--task", "backtap", "--episodes", "1",
                 "--workers", "1", "--quiet", "--out", str(tmp_path / "eval")]) == 0
    rows = [json.loads(x) for x in (tmp_path / "eval" / "episodes.jsonl").read_text()
            .splitlines()]
    assert len(rows) == 1 and "success" in rows[0]


def test_a_hub_model_name_resolves_from_the_local_cache(tiny, tmp_path, monkeypatch):
    """A released checkpoint names `nvidia/Cosmos-Reason2-2B`: found in the Hugging Face cache
    (the layout `hf download` leaves) with no network and no download."""
    hub = pytest.importorskip("huggingface_hub")
    from univlat.model.gr00t.processor import resolve_model_dir

    cache = tmp_path / "hub"
    repo = cache / "models--nvidia--Cosmos-Reason2-2B"
    snap = repo / "snapshots" / ("0" * 40)
    shutil.copytree(tiny / "tiny-qwen3-vl", snap)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text("0" * 40)
    monkeypatch.setattr(hub.constants, "HF_HUB_CACHE", str(cache))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    assert resolve_model_dir("nvidia/Cosmos-Reason2-2B", tmp_path, download=False) == snap
    with pytest.raises(FileNotFoundError, match="Cosmos-Reason2-8B"):
        resolve_model_dir("nvidia/Cosmos-Reason2-8B", tmp_path, download=False)
