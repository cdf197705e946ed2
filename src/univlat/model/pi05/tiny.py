"""A small random pi0.5 checkpoint in exactly a released layout, for tests and for users
without the weights (`univlat checkpoint make-tiny --kind pi05 OUT [--layout openpi]`).

- `lerobot` (as `lerobot/pi05_base`): config.json is a PI05Config (`"type": "pi05"`), one
  model.safetensors whose keys carry no `model.` prefix, the VLM's tied embedding stored as
  `...embed_tokens.weight` with its LM head beside it, the expert's unused LM head, LeRobot's
  normaliser files (`policy_preprocessor.json` and its safetensors of q01/q99/mean/std);
- `openpi` (its PyTorch conversion): config.json with `action_dim`, `action_horizon`, the
  variants and `precision`; the tied pair stored once, as `paligemma.lm_head.weight`;
  `assets/<id>/norm_stats.json`.

Both have bf16 tensors by default, the release's 32-wide actions and 50-step horizon, and
small widths (defined under `univlat.gemma_variants` / `univlat.vision` / `univlat.vocab_size`
in config.json, since the release's variant names fix the full sizes). The tokenizer is a
byte-level stand-in for PaliGemma's (BOS 2 first, pad 0), in `tokenizer/`.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from univlat.config import GemmaShape, SiglipShape
from univlat.model.release_io import building_dir, seeded_weights, write_weights

# 8 query heads as in the release (LeRobot's joint attention assumes 8), 1 key/value head
TINY_VLM = GemmaShape(width=64, depth=2, mlp_dim=128, num_heads=8, num_kv_heads=1, head_dim=8)
TINY_EXPERT = GemmaShape(width=48, depth=2, mlp_dim=96, num_heads=8, num_kv_heads=1,
                         head_dim=8)
TINY_VISION = SiglipShape(hidden_size=48, num_layers=2, num_heads=2, intermediate_size=96,
                          patch_size=14, image_size=56)
TINY_VOCAB = 384  # 4 specials + 256 bytes + room
SPECIALS = ("<pad>", "<eos>", "<bos>", "<unk>")  # Gemma's ids 0..3
STATE_DIM = 32


def write_tokenizer(out: Path) -> Path:
    """A byte-level tokenizer that behaves like PaliGemma's where pi0.5 relies on it: <bos>
    (2) prepended, <pad> (0) for padding, no <eos>."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors

    out.mkdir(parents=True, exist_ok=True)
    alphabet = sorted(pre_tokenizers.ByteLevel.alphabet())
    vocab = {tok: i for i, tok in enumerate(SPECIALS)}
    vocab.update({ch: i + len(SPECIALS) for i, ch in enumerate(alphabet)})
    tok = Tokenizer(models.BPE(vocab=vocab, merges=[], unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    tok.add_special_tokens(list(SPECIALS))
    tok.post_processor = processors.TemplateProcessing(single="<bos> $A",
                                                       special_tokens=[("<bos>", 2)])
    tok.save(str(out / "tokenizer.json"))
    (out / "tokenizer_config.json").write_text(json.dumps({
        "tokenizer_class": "PreTrainedTokenizerFast", "pad_token": "<pad>",
        "bos_token": "<bos>", "eos_token": "<eos>", "unk_token": "<unk>",
        "padding_side": "right", "model_max_length": 4096}, indent=2))
    return out


def tiny_release_config(layout: str, vocab_size: int) -> dict[str, Any]:
    custom = {"gemma_variants": {"tiny_vlm": dataclasses.asdict(TINY_VLM),
                                 "tiny_expert": dataclasses.asdict(TINY_EXPERT)},
              "vision": dataclasses.asdict(TINY_VISION), "vocab_size": vocab_size}
    if layout == "openpi":
        return {"action_dim": 32, "action_horizon": 50, "paligemma_variant": "tiny_vlm",
                "action_expert_variant": "tiny_expert", "precision": "bfloat16",
                "univlat": custom}
    return {"type": "pi05", "paligemma_variant": "tiny_vlm",
            "action_expert_variant": "tiny_expert", "dtype": "float32", "chunk_size": 50,
            "n_action_steps": 50, "max_state_dim": 32, "max_action_dim": 32,
            "num_inference_steps": 10, "time_sampling_beta_alpha": 1.5,
            "time_sampling_beta_beta": 1.0, "time_sampling_scale": 0.999,
            "time_sampling_offset": 0.001, "min_period": 0.004, "max_period": 4.0,
            "image_resolution": [TINY_VISION.image_size, TINY_VISION.image_size],
            "empty_cameras": 0, "tokenizer_max_length": 200,
            "input_features": {
                "observation.images.base_0_rgb": {"type": "VISUAL", "shape": [3, 56, 56]},
                "observation.images.left_wrist_0_rgb": {"type": "VISUAL",
                                                        "shape": [3, 56, 56]},
                "observation.state": {"type": "STATE", "shape": [STATE_DIM]}},
            "output_features": {"action": {"type": "ACTION", "shape": [32]}},
            "normalization_mapping": {"VISUAL": "IDENTITY", "STATE": "QUANTILES",
                                      "ACTION": "QUANTILES"},
            "univlat": custom}


def released_shapes(release_dir: Path) -> dict[str, tuple[int, ...]]:
    """Every released tensor's name (as the file spells it) and shape, for this config."""
    from univlat.model.pi05.checkpoint import EXPERT_LM_HEAD, LM_HEAD, file_name
    from univlat.model.pi05.paligemma import build_paligemma, vision_prefix
    from univlat.model.pi05.policy import Pi05ActionExpert
    from univlat.model.pi05.release import policy_config, read_release

    cfg = policy_config(read_release(release_dir), "no_tactile")
    with torch.device("meta"):
        vlm = build_paligemma(cfg.pi05)
        expert = Pi05ActionExpert(cfg)
    vision = vision_prefix(vlm)
    shapes = {file_name(f"backbone.paligemma.{k}", vision): tuple(v.shape)
              for k, v in vlm.state_dict().items()
              if f"backbone.paligemma.{k}" != LM_HEAD}
    shapes.update({file_name(f"action_expert.{k}", vision): tuple(v.shape)
                   for k, v in expert.state_dict().items()})
    shapes[file_name(EXPERT_LM_HEAD, vision)] = (cfg.pi05.vocab_size, cfg.pi05.expert.width)
    return shapes


def _is_norm(name: str, shape: tuple[int, ...]) -> bool:
    return len(shape) == 1 and "norm" in name and name.endswith("weight")


def make_tiny_pi05(out: str | Path, layout: str = "lerobot", seed: int = 0,
                   dtype: torch.dtype = torch.bfloat16, vocab_size: int = TINY_VOCAB) -> Path:
    """Write the tiny checkpoint (see the module docstring); returns its directory."""
    if layout not in ("lerobot", "openpi"):
        raise ValueError(f"layout: expected 'lerobot' or 'openpi', got {layout!r}")
    with building_dir(Path(out)) as tmp:
        (tmp / "config.json").write_text(json.dumps(tiny_release_config(layout, vocab_size),
                                                    indent=2))
        write_tokenizer(tmp / "tokenizer")
        shapes = released_shapes(tmp)
        state = seeded_weights(shapes, seed, _is_norm)
        embed = "paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight"
        lm_head = "paligemma_with_expert.paligemma.lm_head.weight"
        if layout == "openpi":  # save_model keeps one name of the tied pair
            state[lm_head] = state.pop(embed)
        else:
            state[lm_head] = state[embed].clone()  # equal, stored twice as LeRobot does
        write_weights(tmp, {k: v.to(dtype) for k, v in state.items()}, shard_bytes=2**40)
        _write_stats(tmp, layout, np.random.default_rng(seed))
    return Path(out)


def write_random_release(out: str | Path, seed: int = 0, dtype: torch.dtype = torch.bfloat16
                         ) -> Path:
    """A random checkpoint at `lerobot/pi05_base`'s full size and layout (Gemma 2B + 300M,
    SigLIP so400m/14 at 224 px, the tied embedding stored once as the LM head, one
    model.safetensors), for load-memory benchmarks: each tensor drawn straight in `dtype`, so
    memory stays near the file's size. The tokenizer is the byte-level stand-in."""
    from safetensors.torch import save_file

    from univlat.model.pi05.release import RELEASED_DEFAULTS

    config = {**RELEASED_DEFAULTS, "input_features": {
        **{f"observation.images.{v}": {"type": "VISUAL", "shape": [3, 224, 224]}
           for v in ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")},
        "observation.state": {"type": "STATE", "shape": [STATE_DIM]}},
        "output_features": {"action": {"type": "ACTION", "shape": [32]}}}
    with building_dir(Path(out)) as tmp:
        (tmp / "config.json").write_text(json.dumps(config, indent=2))
        write_tokenizer(tmp / "tokenizer")
        shapes = released_shapes(tmp)
        shapes.pop("paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight")
        shapes["paligemma_with_expert.paligemma.lm_head.weight"] = (257_152, 2048)
        g = torch.Generator().manual_seed(seed)
        state = {}
        for name in sorted(shapes):
            t = torch.empty(shapes[name], dtype=dtype)
            state[name] = (t.normal_(1.0, 0.1, generator=g) if _is_norm(name, shapes[name])
                           else t.normal_(0.0, 0.02, generator=g))
        save_file(state, str(tmp / "model.safetensors"), metadata={"format": "pt"})
        del state
        _write_stats(tmp, "lerobot", np.random.default_rng(seed))
    return Path(out)


def _stats(dim: int, rng: np.random.Generator) -> dict[str, list[float]]:
    q01 = -1.0 - rng.random(dim)
    q99 = 1.0 + rng.random(dim)
    return {"q01": q01.tolist(), "q99": q99.tolist(), "mean": ((q01 + q99) / 2).tolist(),
            "std": ((q99 - q01) / 4).tolist(), "min": (q01 - 0.1).tolist(),
            "max": (q99 + 0.1).tolist()}


def _write_stats(out: Path, layout: str, rng: np.random.Generator) -> None:
    state, action = _stats(STATE_DIM, rng), _stats(32, rng)
    if layout == "openpi":
        d = out / "assets" / "tiny_robot"
        d.mkdir(parents=True)
        keep = ("mean", "std", "q01", "q99")
        (d / "norm_stats.json").write_text(json.dumps({"norm_stats": {
            "state": {k: state[k] for k in keep}, "actions": {k: action[k] for k in keep}}}))
        return
    from safetensors.torch import save_file

    fname = "policy_preprocessor_step_2_normalizer_processor.safetensors"
    flat = {f"{feature}.{s}": torch.tensor(v, dtype=torch.float32)
            for feature, st in (("observation.state", state), ("action", action))
            for s, v in st.items()}
    save_file(flat, str(out / fname))
    (out / "policy_preprocessor.json").write_text(json.dumps({
        "name": "policy_preprocessor",
        "steps": [{"registry_name": "rename_observations_processor", "config": {}},
                  {"registry_name": "to_batch_processor", "config": {}},
                  {"registry_name": "normalizer_processor", "config": {"eps": 1e-8},
                   "state_file": fname}]}, indent=2))
