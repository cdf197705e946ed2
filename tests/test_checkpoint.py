from __future__ import annotations

import json

import pytest
import torch
from conftest import make_batch, tiny_config
from safetensors.torch import load_file, save_file

from univlat.config import ConfigError, PolicyConfig, make_config
from univlat.data.normalize import Normalizer
from univlat.data.synthetic import make_backtap_episodes
from univlat.model.inference import ChunkPredictor
from univlat.model.policy import UniVLaTPolicy
from univlat.train.checkpoint import (
    CheckpointError,
    export_policy,
    load_policy,
    save_model_files,
    write_atomically,
)


def _trained_like(variant: str = "univlat") -> UniVLaTPolicy:
    torch.manual_seed(0)
    model = UniVLaTPolicy(tiny_config(variant))
    with torch.no_grad():  # move every weight off its init so a missed tensor would show
        for p in model.parameters():
            if p.requires_grad:
                p.add_(0.01 * torch.randn_like(p))
    return model.eval()


def _chunk(model: UniVLaTPolicy, batch: dict) -> torch.Tensor:
    return model.predict_chunk(batch, generator=torch.Generator().manual_seed(11))


def test_save_load_gives_identical_predictions(tmp_path):
    model = _trained_like()
    batch = make_batch(model.cfg)
    write_atomically(tmp_path / "ck", lambda d: save_model_files(d, model, None))
    loaded, norm = load_policy(tmp_path / "ck", inference_only=False)
    assert norm is None
    torch.testing.assert_close(_chunk(loaded, batch), _chunk(model, batch), rtol=0, atol=0)
    torch.manual_seed(2)
    a = loaded(batch)["loss"]
    torch.manual_seed(2)
    b = model(batch)["loss"]
    torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_export_drops_predictors_and_teachers_and_predicts_the_same(tmp_path):
    model = _trained_like()
    norm = Normalizer.fit(make_backtap_episodes(1, frames=50))
    write_atomically(tmp_path / "ck", lambda d: save_model_files(d, model, norm))
    export_policy(tmp_path / "ck", tmp_path / "deploy")
    keys = load_file(str(tmp_path / "deploy" / "model.safetensors")).keys()
    assert not [k for k in keys if k.startswith("tactile_aux.")]
    frozen = ("backbone.text_encoder", "backbone.image_encoder")
    assert not [k for k in keys if k.startswith(frozen)]
    assert any(k.startswith("tactile.spatial.") for k in keys)
    deployed, _ = load_policy(tmp_path / "deploy")
    assert deployed.tactile_aux is None and deployed.inference_only
    batch = make_batch(model.cfg)
    torch.testing.assert_close(_chunk(deployed, batch), _chunk(model, batch), rtol=0, atol=0)
    predictor = ChunkPredictor.from_checkpoint(tmp_path / "deploy")
    assert predictor.normalizer.to_dict() == norm.to_dict()


def test_loading_reports_missing_and_misshapen_tensors(tmp_path):
    model = _trained_like()
    write_atomically(tmp_path / "ck", lambda d: save_model_files(d, model, None))
    path = tmp_path / "ck" / "model.safetensors"
    state = load_file(str(path))
    state["action_head.position_embedding.weight"] = torch.zeros(3, 3)
    save_file(state, str(path))
    with pytest.raises(CheckpointError, match=r"position_embedding.weight has shape \(3, 3\)"):
        load_policy(tmp_path / "ck")
    del state["action_head.position_embedding.weight"]
    save_file(state, str(path))
    with pytest.raises(CheckpointError, match=r"missing keys.*position_embedding"):
        load_policy(tmp_path / "ck")
    path.write_bytes(b"not a safetensors file")
    with pytest.raises(CheckpointError, match="cannot read"):
        load_policy(tmp_path / "ck")
    with pytest.raises(CheckpointError, match=r"missing config\.json"):
        load_policy(tmp_path)


def test_failed_write_leaves_the_previous_checkpoint_intact(tmp_path):
    (tmp_path / "ck").mkdir()
    (tmp_path / "ck" / "marker").write_text("old")

    def boom(d):
        (d / "half").write_text("partial")
        raise OSError("disk full")

    with pytest.raises(OSError):
        write_atomically(tmp_path / "ck", boom)
    assert (tmp_path / "ck" / "marker").read_text() == "old"
    assert not (tmp_path / "ck" / "half").exists()


def test_config_round_trip_and_errors(tmp_path):
    cfg = make_config("gr00t", "delta_targets", **{"head.num_layers": 4})
    cfg.save(tmp_path / "c.json")
    again = PolicyConfig.load(tmp_path / "c.json")
    assert again == cfg and again.prediction.targets == "delta"
    data = json.loads((tmp_path / "c.json").read_text())
    data["head"]["num_layerz"] = 3
    with pytest.raises(ConfigError, match=r"head\.: unknown key\(s\) \['num_layerz'\]"):
        PolicyConfig.from_dict(data)
    with pytest.raises(ConfigError, match=r"variant: expected one of .* got 'nope'"):
        make_config("tiny", "nope")
    with pytest.raises(ConfigError, match="unknown key 'widht'"):
        make_config("tiny", "univlat", **{"head.widht": 3})
