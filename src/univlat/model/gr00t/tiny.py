"""A small random GR00T N1.7 checkpoint in exactly the released layout, for tests and for users
without the real weights (`univlat checkpoint make-tiny --kind gr00t-n1.7 OUT`).

What it writes, as the release lays it out:

    OUT/config.json                      model_type Gr00tN1d7, the release's fields at small
                                         widths; model_name "tiny-qwen3-vl" (inside OUT)
    OUT/model-0000{1,2}-of-00002.safetensors + model.safetensors.index.json
                                         backbone.model.* (Qwen3-VL, `select_layer` layers) and
                                         action_head.*, bf16, the tied lm_head included
    OUT/processor_config.json            Gr00tN1d7Processor kwargs, the unitree_g1_sonic
                                         modality config (46-dim state groups, motion token)
    OUT/statistics.json, embodiment_id.json
    OUT/tiny-qwen3-vl/                   config.json (Qwen3-VL, 4 LLM layers, 320-token vocab),
                                         a byte-level tokenizer with Qwen's special tokens and
                                         chat template, preprocessor_config.json

The per-embodiment tensors keep the release's 32 x 132 rows, so indexing and padding are real.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from univlat.data.modality import LANGUAGE_KEY, SONIC_ACTION_GROUPS, SONIC_STATE_GROUPS
from univlat.model.gr00t.images import ImageSettings, PatchSpec
from univlat.model.gr00t.processor import (
    BUILTIN_EMBODIMENT_IDS,
    EMBODIMENT_IDS,
    PROCESSOR_CONFIG,
    STATISTICS,
)
from univlat.model.gr00t.release import DEFAULT_TAG, RELEASED_CONFIG
from univlat.model.release_io import building_dir, seeded_weights, write_weights

TINY_MODEL_DIR = "tiny-qwen3-vl"
SPECIAL_TOKENS = ("<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|vision_start|>",
                  "<|vision_end|>", "<|image_pad|>", "<|video_pad|>")  # ids 256..262
CHAT_TEMPLATE = (
    "{%- for message in messages -%}"
    "{{- '<|im_start|>' + message['role'] + '\\n' -}}"
    "{%- if message['content'] is string -%}{{- message['content'] -}}"
    "{%- else -%}{%- for item in message['content'] -%}"
    "{%- if item['type'] == 'image' -%}{{- '<|vision_start|><|image_pad|><|vision_end|>' -}}"
    "{%- elif item['type'] == 'text' -%}{{- item['text'] -}}{%- endif -%}"
    "{%- endfor -%}{%- endif -%}"
    "{{- '<|im_end|>\\n' -}}"
    "{%- endfor -%}"
    "{%- if add_generation_prompt -%}{{- '<|im_start|>assistant\\n' -}}{%- endif -%}")

TINY_QWEN3VL: dict[str, Any] = {
    "model_type": "qwen3_vl", "architectures": ["Qwen3VLForConditionalGeneration"],
    "image_token_id": 261, "video_token_id": 262, "vision_start_token_id": 259,
    "vision_end_token_id": 260, "tie_word_embeddings": True,
    "text_config": {"model_type": "qwen3_vl_text", "hidden_size": 128,
                    "intermediate_size": 256, "num_hidden_layers": 4, "num_attention_heads": 4,
                    "num_key_value_heads": 2, "head_dim": 32, "hidden_act": "silu",
                    "rms_norm_eps": 1e-6, "vocab_size": 320, "max_position_embeddings": 4096,
                    "rope_theta": 5000000.0, "attention_bias": False, "attention_dropout": 0.0,
                    "rope_scaling": {"mrope_interleaved": True, "mrope_section": [6, 5, 5],
                                     "rope_type": "default"},
                    "bos_token_id": 256, "eos_token_id": 258, "tie_word_embeddings": True},
    "vision_config": {"model_type": "qwen3_vl", "depth": 4, "hidden_size": 64,
                      "intermediate_size": 128, "num_heads": 4, "out_hidden_size": 128,
                      "deepstack_visual_indexes": [1, 2, 3], "patch_size": 16,
                      "temporal_patch_size": 2, "spatial_merge_size": 2, "in_channels": 3,
                      "num_position_embeddings": 2304, "hidden_act": "gelu_pytorch_tanh"},
}

#: nvidia/Cosmos-Reason2-2B's layout (a Qwen3-VL-2B; the values LeRobot builds it from), for
#: full-size random checkpoints (load-memory benchmarks) when the real config is not at hand
RELEASED_QWEN3VL: dict[str, Any] = {
    "model_type": "qwen3_vl", "architectures": ["Qwen3VLForConditionalGeneration"],
    "image_token_id": 151655, "video_token_id": 151656, "vision_start_token_id": 151652,
    "vision_end_token_id": 151653, "tie_word_embeddings": True,
    "text_config": {"model_type": "qwen3_vl_text", "hidden_size": 2048,
                    "intermediate_size": 6144, "num_hidden_layers": 28,
                    "num_attention_heads": 16, "num_key_value_heads": 8, "head_dim": 128,
                    "hidden_act": "silu", "rms_norm_eps": 1e-6, "vocab_size": 151936,
                    "max_position_embeddings": 262144, "rope_theta": 5000000.0,
                    "attention_bias": False, "attention_dropout": 0.0,
                    "rope_scaling": {"mrope_interleaved": True, "mrope_section": [24, 20, 20],
                                     "rope_type": "default"},
                    "bos_token_id": 151643, "eos_token_id": 151645, "tie_word_embeddings": True},
    "vision_config": {"model_type": "qwen3_vl", "depth": 24, "hidden_size": 1024,
                      "intermediate_size": 4096, "num_heads": 16, "out_hidden_size": 2048,
                      "deepstack_visual_indexes": [5, 11, 17], "patch_size": 16,
                      "temporal_patch_size": 2, "spatial_merge_size": 2, "in_channels": 3,
                      "num_position_embeddings": 2304, "hidden_act": "gelu_pytorch_tanh"},
}

TINY_RELEASE: dict[str, Any] = copy.deepcopy(RELEASED_CONFIG)
TINY_RELEASE.update({
    "model_name": TINY_MODEL_DIR, "select_layer": 2, "hidden_size": 64,
    "input_embedding_dim": 96, "backbone_embedding_dim": 128,
    "diffusion_model_cfg": {**RELEASED_CONFIG["diffusion_model_cfg"], "num_layers": 4,
                            "num_attention_heads": 4, "attention_head_dim": 24,
                            "output_dim": 64},
    "vl_self_attention_cfg": {**RELEASED_CONFIG["vl_self_attention_cfg"], "num_layers": 2,
                              "num_attention_heads": 4, "attention_head_dim": 32},
})


def write_tiny_qwen3vl(out: str | Path, config: dict[str, Any] | None = None) -> Path:
    """A Qwen3-VL model directory without weights: config, tokenizer, chat template and image
    processor settings (all a GR00T checkpoint's `model_name` must provide)."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(config or TINY_QWEN3VL, indent=2))
    alphabet = sorted(pre_tokenizers.ByteLevel.alphabet())
    tok = Tokenizer(models.BPE(vocab={ch: i for i, ch in enumerate(alphabet)}, merges=[]))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    tok.add_special_tokens(list(SPECIAL_TOKENS))
    tok.save(str(out / "tokenizer.json"))
    (out / "tokenizer_config.json").write_text(json.dumps({
        "tokenizer_class": "PreTrainedTokenizerFast", "pad_token": "<|endoftext|>",
        "eos_token": "<|im_end|>", "padding_side": "left", "model_max_length": 4096,
        "chat_template": CHAT_TEMPLATE}, indent=2))
    (out / "chat_template.jinja").write_text(CHAT_TEMPLATE)
    image = PatchSpec(min_pixels=4096, max_pixels=1048576).to_json()
    (out / "preprocessor_config.json").write_text(json.dumps(
        {**image, "processor_class": "Qwen3VLProcessor"}, indent=2))
    (out / "video_preprocessor_config.json").write_text(json.dumps(
        {**image, "video_processor_type": "Qwen3VLVideoProcessor"}, indent=2))
    return out


def _groups_stats(groups: tuple[tuple[str, int], ...], rng: np.random.Generator
                  ) -> dict[str, dict[str, list[float]]]:
    out = {}
    for name, dim in groups:
        lo = rng.uniform(-2, -0.5, dim)
        hi = rng.uniform(0.5, 2, dim)
        out[name] = {"min": lo.tolist(), "max": hi.tolist(), "mean": ((lo + hi) / 2).tolist(),
                     "std": ((hi - lo) / 4).tolist(), "q01": (lo * 0.95).tolist(),
                     "q99": (hi * 0.95).tolist()}
    return out


def sonic_modality_config(views: tuple[str, ...] = ("ego_view_left", "ego_view_right"),
                          horizon: int = 40) -> dict[str, Any]:
    """The unitree_g1_sonic modality config as our G1 recordings carry it."""
    return {
        "video": {"delta_indices": [0], "modality_keys": list(views)},
        "state": {"delta_indices": [0], "modality_keys": [g for g, _ in SONIC_STATE_GROUPS],
                  "sin_cos_embedding_keys": None, "mean_std_embedding_keys": None},
        "action": {"delta_indices": list(range(horizon)),
                   "modality_keys": [g for g, _ in SONIC_ACTION_GROUPS],
                   "action_configs": [{"rep": "ABSOLUTE", "type": "NON_EEF",
                                       "format": "DEFAULT", "state_key": None}]},
        "language": {"delta_indices": [0], "modality_keys": [LANGUAGE_KEY]},
    }


def processor_config(model_name: str, image: ImageSettings | None = None,
                     tag: str = DEFAULT_TAG, state_dropout_prob: float = 0.2,
                     modality: dict[str, Any] | None = None) -> dict[str, Any]:
    kwargs = {"modality_configs": {tag: modality or sonic_modality_config()},
              **(image or ImageSettings()).to_processor_kwargs(), "model_name": model_name,
              "model_type": "qwen", "formalize_language": True, "max_state_dim": 132,
              "max_action_dim": 132, "max_action_horizon": 40, "use_percentiles": True,
              "clip_outliers": True, "apply_sincos_state_encoding": False,
              "use_relative_action": False, "exclude_state": False,
              "state_dropout_prob": state_dropout_prob}
    return {"processor_class": "Gr00tN1d7Processor", "processor_kwargs": kwargs}


def tiny_weights(release: dict[str, Any], qwen_dir: Path, seed: int = 0
                 ) -> dict[str, torch.Tensor]:
    """Random fp32 weights of every released tensor (`backbone.model.*`, `action_head.*`),
    drawn from one seeded CPU generator in sorted-name order, so they depend on the shapes
    alone (not on a library's initialisers): N(0, 0.02^2), norm weights 1 + N(0, 0.1^2)."""
    from univlat.model.action_head import FlowMatchingActionHead
    from univlat.model.gr00t.release import policy_config
    from univlat.model.qwen3vl_backbone import build_qwen3vl

    with torch.device("meta"):
        qwen = build_qwen3vl(qwen_dir, int(release["select_layer"]))
        head = FlowMatchingActionHead(policy_config(release, "no_tactile").head)
    shapes = {f"backbone.model.{k}": tuple(v.shape) for k, v in qwen.state_dict().items()}
    shapes.update({f"action_head.{k}": tuple(v.shape) for k, v in head.state_dict().items()})
    tied = "backbone.model.lm_head.weight"
    shapes.pop(tied)
    out = seeded_weights(shapes, seed, lambda name, shape: name.endswith("weight") and len(
        shape) == 1 and ("norm" in name or "vlln" in name))
    out[tied] = out["backbone.model.model.language_model.embed_tokens.weight"]
    return out


def make_tiny_gr00t(out: str | Path, seed: int = 0, shards: int = 2,
                    dtype: torch.dtype = torch.bfloat16, tied_lm_head: bool = True) -> Path:
    """Write the tiny checkpoint (see the module docstring); returns its directory."""
    with building_dir(Path(out)) as tmp:
        qwen_dir = write_tiny_qwen3vl(tmp / TINY_MODEL_DIR)
        state = tiny_weights(TINY_RELEASE, qwen_dir, seed)
        if not tied_lm_head:
            state.pop("backbone.model.lm_head.weight", None)
        cast = {k: v.to(dtype) for k, v in state.items()}
        total = sum(t.numel() * t.element_size() for t in cast.values())
        largest = max(t.numel() * t.element_size() for t in cast.values())
        write_weights(tmp, cast, shard_bytes=total // shards + largest if shards > 1
                      else total + 1)
        (tmp / "config.json").write_text(json.dumps(TINY_RELEASE, indent=2))
        (tmp / PROCESSOR_CONFIG).write_text(json.dumps(processor_config(TINY_MODEL_DIR),
                                                       indent=2))
        rng = np.random.default_rng(seed)
        (tmp / STATISTICS).write_text(json.dumps({DEFAULT_TAG: {
            "state": _groups_stats(SONIC_STATE_GROUPS, rng),
            "action": _groups_stats(SONIC_ACTION_GROUPS, rng)}}, indent=2))
        (tmp / EMBODIMENT_IDS).write_text(json.dumps(BUILTIN_EMBODIMENT_IDS, indent=2))
    return Path(out)


def weights_checksum(state: dict[str, torch.Tensor]) -> str:
    """sha256 over names and fp32 bytes, to tell whether two sets of weights are the same."""
    import hashlib

    h = hashlib.sha256()
    for name in sorted(state):
        h.update(name.encode())
        h.update(state[name].detach().float().contiguous().numpy().tobytes())
    return h.hexdigest()


def write_random_release(out: str | Path, release: dict[str, Any] | None = None,
                         qwen: dict[str, Any] | None = None, seed: int = 0,
                         dtype: torch.dtype = torch.bfloat16,
                         shard_bytes: int = 4 * 2**30) -> Path:
    """A random checkpoint at the release's full size and layout (by default the released
    config.json and Cosmos-Reason2's Qwen3-VL layout): written shard by shard, so memory stays
    near one shard; the model directory carries a stand-in tokenizer (enough to load)."""
    from safetensors.torch import save_file

    from univlat.model.action_head import FlowMatchingActionHead
    from univlat.model.gr00t.release import policy_config
    from univlat.model.qwen3vl_backbone import build_qwen3vl

    release = copy.deepcopy(release or RELEASED_CONFIG)
    out = Path(out)
    out.mkdir(parents=True)
    name = "random-qwen3-vl"
    qdir = write_tiny_qwen3vl(out / name, qwen or RELEASED_QWEN3VL)
    release["model_name"] = name
    with torch.device("meta"):
        model = build_qwen3vl(qdir, int(release["select_layer"]))
        head = FlowMatchingActionHead(policy_config(release, "no_tactile").head)
    shapes = {f"backbone.model.{k}": tuple(v.shape) for k, v in model.state_dict().items()
              if k != "lm_head.weight"}
    shapes.update({f"action_head.{k}": tuple(v.shape) for k, v in head.state_dict().items()})
    g = torch.Generator().manual_seed(seed)
    names, shard, size, files, weight_map = sorted(shapes), {}, 0, [], {}

    def flush() -> None:
        fname = f"model-{len(files) + 1:05d}.safetensors"
        save_file(shard, str(out / fname), metadata={"format": "pt"})
        weight_map.update(dict.fromkeys(shard, fname))
        files.append(fname)

    for n in names:
        t = (torch.randn(shapes[n], generator=g) * 0.02).to(dtype)
        b = t.numel() * t.element_size()
        if shard and size + b > shard_bytes:
            flush()
            shard, size = {}, 0
        shard[n] = t
        size += b
    flush()
    final = {}
    for i, f in enumerate(files):  # transformers' names: model-0000i-of-0000n
        new = f"model-{i + 1:05d}-of-{len(files):05d}.safetensors"
        (out / f).rename(out / new)
        final[f] = new
    total = sum((out / f).stat().st_size for f in final.values())
    (out / "model.safetensors.index.json").write_text(json.dumps(
        {"metadata": {"total_size": total},
         "weight_map": {k: final[v] for k, v in weight_map.items()}}, indent=2))
    (out / "config.json").write_text(json.dumps(release, indent=2))
    (out / PROCESSOR_CONFIG).write_text(json.dumps(processor_config(name), indent=2))
    rng = np.random.default_rng(seed)
    (out / STATISTICS).write_text(json.dumps({DEFAULT_TAG: {
        "state": _groups_stats(SONIC_STATE_GROUPS, rng),
        "action": _groups_stats(SONIC_ACTION_GROUPS, rng)}}))
    (out / EMBODIMENT_IDS).write_text(json.dumps(BUILTIN_EMBODIMENT_IDS, indent=2))
    return out
