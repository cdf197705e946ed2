from __future__ import annotations

import json

import pytest
import torch
from conftest import tiny_config
from safetensors.torch import save_file

from univlat.model.policy import UniVLaTPolicy
from univlat.model.pretrained import load_gr00t_action_head


def _released_like(tmp_path, policy: UniVLaTPolicy, sharded: bool = True):
    """A checkpoint in the released layout: action_head.* + backbone.model.*, two shards."""
    head = {k: v.clone() for k, v in policy.state_dict().items() if k.startswith("action_head.")}
    head["action_head.some_release_only_buffer"] = torch.zeros(2)
    names = sorted(head)
    half = len(names) // 2
    shards = {"model-00001-of-00002.safetensors": {k: head[k] for k in names[:half]},
              "model-00002-of-00002.safetensors": {k: head[k] for k in names[half:]}}
    shards["model-00002-of-00002.safetensors"]["backbone.model.lm_head.weight"] = torch.ones(3)
    weight_map = {}
    for fname, tensors in shards.items():
        save_file(tensors, str(tmp_path / fname))
        weight_map.update(dict.fromkeys(tensors, fname))
    (tmp_path / "model.safetensors.index.json").write_text(json.dumps({"weight_map": weight_map}))
    return head


def test_released_head_loads_bitwise_and_leaves_tactile_modules_new(tmp_path):
    torch.manual_seed(1)
    source = UniVLaTPolicy(tiny_config("univlat"))
    released = _released_like(tmp_path, source)
    torch.manual_seed(2)
    target = UniVLaTPolicy(tiny_config("univlat"))
    report = load_gr00t_action_head(target, tmp_path)
    sd = target.state_dict()
    for k in report.loaded:
        assert torch.equal(sd[k], released[k]), k
    assert len(report.loaded) == len(released) - 1
    assert report.unused_in_checkpoint == ["action_head.some_release_only_buffer"]
    assert report.new_in_policy == []  # every head tensor of ours exists in the release
    # the proprio teacher restarts from the released state encoder
    torch.testing.assert_close(target.tactile_aux.state_target.module.layer1.W,
                               target.action_head.state_encoder.layer1.W)
    assert not torch.equal(target.tactile.spatial.queries, source.tactile.spatial.queries)
    src_head, tgt_head = source.action_head.state_dict(), target.action_head.state_dict()
    assert all(torch.equal(src_head[k], tgt_head[k]) for k in src_head)


def test_shape_mismatch_names_the_tensor(tmp_path):
    target = UniVLaTPolicy(tiny_config("univlat"))
    save_file({"action_head.position_embedding.weight": torch.zeros(7, 7)},
              str(tmp_path / "model.safetensors"))
    with pytest.raises(ValueError, match=r"position_embedding\.weight: checkpoint shape \(7, 7\)"):
        load_gr00t_action_head(target, tmp_path)
    with pytest.raises(FileNotFoundError, match=r"no model\.safetensors"):
        load_gr00t_action_head(target, tmp_path / "nowhere")
    save_file({"backbone.model.x": torch.zeros(1)}, str(tmp_path / "model.safetensors"))
    with pytest.raises(ValueError, match="no 'action_head"):
        load_gr00t_action_head(target, tmp_path)


def test_training_can_start_from_a_released_head(tmp_path):
    from univlat.data.normalize import Normalizer
    from univlat.data.synthetic import make_backtap_episodes
    from univlat.data.windows import WindowDataset
    from univlat.train.trainer import RunSettings, train_policy

    torch.manual_seed(7)
    source = UniVLaTPolicy(tiny_config("univlat"))
    released = _released_like(tmp_path, source)
    eps = make_backtap_episodes(1, frames=50)
    norm = Normalizer.fit(eps)
    cfg = tiny_config("univlat", **{"optim.steps": 1, "optim.batch_size": 2, "optim.lr": 0.0})
    model, _ = train_policy(cfg, WindowDataset(eps, normalizer=norm), norm,
                            RunSettings(out_dir=tmp_path / "run", progress=False,
                                        tensorboard=False, init_head=tmp_path))
    sd = model.state_dict()  # lr 0: one step leaves the released weights where they were
    assert torch.equal(sd["action_head.model.proj_out_2.weight"],
                       released["action_head.model.proj_out_2.weight"])
