"""`univlat checkpoint inspect`: what a GR00T N1.7 or pi0.5 checkpoint is and what loading it as
a variant would do, from the headers alone; a non-zero exit when it would not load."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch

pytest.importorskip("transformers")

from safetensors.torch import load_file, save_file

from univlat.cli import main
from univlat.model.gr00t.tiny import make_tiny_gr00t
from univlat.model.pi05.tiny import make_tiny_pi05


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("inspect")
    return {"gr00t": make_tiny_gr00t(root / "gr00t"),
            "pi05": make_tiny_pi05(root / "pi05", "lerobot")}


def _inspect(capsys, *args: str) -> tuple[int, str]:
    code = main(["checkpoint", "inspect", *map(str, args)])
    return code, capsys.readouterr().out


def test_a_gr00t_checkpoint_is_described_and_its_load_accounted(tiny, capsys):
    code, out = _inspect(capsys, tiny["gr00t"], "--variant", "univlat")
    assert code == 0
    assert "loading as univlat (unitree_g1_sonic, projector row 11, state 46, action 64): " \
           "212 tensors loaded" in out
    assert "ignored backbone.model.lm_head.weight: the unused LM head, tied" in out
    assert "new, initialised: 65 tensors of the tactile pathway" in out
    code, out = _inspect(capsys, tiny["gr00t"], "--variant", "no_tactile", "--json")
    report = json.loads(out)
    assert code == 0 and report["load"]["ok"] and report["load"]["new"] == {}


def test_a_pi05_checkpoint_on_the_g1_or_its_own_interface(tiny, capsys):
    code, out = _inspect(capsys, tiny["pi05"], "--variant", "univlat")
    assert code == 0 and "state 46, action 64, horizon 40" in out
    assert "ignored action_in_proj.weight: re-initialised: the action width is 64, the " \
           "release's 32" in out
    assert "new, initialised: 65 tensors of the tactile pathway and proprio token" in out
    code, out = _inspect(capsys, tiny["pi05"], "--variant", "no_tactile",
                         "--released-interface", "--json")
    load = json.loads(out)["load"]
    assert code == 0 and load["new"] == {}  # pi0.5 as released: every tensor loads
    assert not any(k.startswith("action_in_proj") for k in load["ignored"])


@pytest.mark.parametrize("kind, key", [
    ("gr00t", "action_head.position_embedding.weight"),
    ("pi05", "paligemma_with_expert.gemma_expert.model.layers.0.mlp.up_proj.weight")])
def test_a_checkpoint_that_would_not_load_exits_non_zero_naming_the_key(tiny, tmp_path, capsys,
                                                                        kind, key):
    ckpt = tmp_path / kind
    shutil.copytree(tiny[kind], ckpt)
    files = sorted(ckpt.glob("*.safetensors"))
    for f in files:
        state = load_file(str(f))
        if key in state:
            del state[key]
            save_file(state, str(f), metadata={"format": "pt"})
            break
    else:
        raise AssertionError(f"{key} not in {files}")
    index = ckpt / "model.safetensors.index.json"
    if index.exists():
        data = json.loads(index.read_text())
        data["weight_map"].pop(key)
        index.write_text(json.dumps(data))
    code, out = _inspect(capsys, ckpt, "--variant", "univlat")
    assert code == 1 and "would FAIL" in out and key in out


def test_a_directory_that_is_neither_is_refused(tmp_path, capsys):
    (tmp_path / "config.json").write_text(json.dumps({"model_type": "bert"}))
    assert main(["checkpoint", "inspect", str(tmp_path)]) != 0
    assert "neither a GR00T N1.7 checkpoint" in capsys.readouterr().err


@pytest.mark.parametrize("kind", ["gr00t-n1.7", "pi05"])
def test_make_tiny_writes_float32_checkpoints_with_the_tied_head(kind, tmp_path, capsys):
    """fp32 makes no copy in the cast, so the tied LM head shared the embedding's storage and
    safetensors refused the write; each tensor must be stored on its own."""
    out = tmp_path / "tiny"
    assert main(["checkpoint", "make-tiny", str(out), "--kind", kind, "--dtype", "float32"]) == 0
    stored = {}
    for f in sorted(out.glob("*.safetensors")):
        stored.update(load_file(f))
    assert all(t.dtype == torch.float32 for t in stored.values())
    code, _ = _inspect(capsys, out, "--variant", "univlat")
    assert code == 0
