"""GR00T N1.7's processor: one implementation for training, the server and the simulator.

From a checkpoint's sidecars (processor_config.json, statistics.json, embodiment_id.json) and
its `model_name` (the Qwen3-VL directory with the tokenizer, chat template and image settings):

- language: lower-cased, every character that is neither a word character nor whitespace
  removed (`formalize_language`; whitespace is not collapsed);
- one user message per sample with every frame (time-major, then views, in the modality
  config's order) as an image item, then the text; Qwen's chat template without a generation
  prompt; each `<|image_pad|>` expanded to the image's merged patch count; tokens padded on the
  left, `mm_token_type_ids` 1 on image tokens;
- images through `images.transform_image` (random crop, and the config's rotation and colour
  jitter, only in training) and `images.patchify`;
- state and action statistics from statistics.json, groups concatenated in `modality_keys`
  order, normalised with q01/q99 and clipped (`use_percentiles`), min/max otherwise;
- the embodiment index from embodiment_id.json (`unitree_g1_sonic` -> 11).
"""

from __future__ import annotations

import json
import logging
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from univlat.model.gr00t.images import ImageSettings, PatchSpec, patchify, transform_image
from univlat.model.hub import resolve_companion

log = logging.getLogger(__name__)
PROCESSOR_CONFIG, STATISTICS, EMBODIMENT_IDS = ("processor_config.json", "statistics.json",
                                                "embodiment_id.json")
IMAGE_PAD = "<|image_pad|>"
_NOT_WORD_OR_SPACE = re.compile(r"[^\w\s]")
#: Isaac-GR00T's projector table (processing_gr00t_n1d7.py); a checkpoint's file wins
BUILTIN_EMBODIMENT_IDS = {
    "simpler_env_google": 0, "simpler_env_widowx": 1, "libero_sim": 2, "new_embodiment": 10,
    "robocasa_panda_omron": 10, "robocasa_gr1_tabletop": 10, "unitree_g1_sonic": 11,
    "oxe_droid_relative_eef_relative_joint": 24, "real_g1_relative_eef_relative_joints": 25,
    "unitree_g1_full_body_with_waist_height_nav_cmd": 25,
    "real_r1_pro_sharpa_relative_eef": 26, "xdof_relative_eef_relative_joint": 27,
}


def formalize_language(text: str) -> str:
    return _NOT_WORD_OR_SPACE.sub("", text.lower())


def resolve_model_dir(model_name: str, checkpoint_dir: str | Path | None = None,
                      download: bool = True) -> Path:
    """A Qwen3-VL `model_name` -> a local directory (config, tokenizer and processor files:
    the weights are in the GR00T checkpoint)."""
    return resolve_companion(model_name, "model_name", "config.json", checkpoint_dir, download)


def load_tokenizer(model_dir: Path):
    try:
        from transformers import AutoTokenizer
    except ImportError as err:
        raise ImportError("GR00T N1.7 needs transformers: pip install 'univlat[gr00t]'") from err
    tok = AutoTokenizer.from_pretrained(str(model_dir))
    tok.padding_side = "left"
    if tok.pad_token is None:
        tok.pad_token = "<|endoftext|>"
    return tok


def chat_template(tokenizer: Any, model_dir: Path) -> str:
    """The tokenizer's template, else the processor's (chat_template.jinja / .json)."""
    if getattr(tokenizer, "chat_template", None):
        return tokenizer.chat_template
    jinja = model_dir / "chat_template.jinja"
    if jinja.is_file():
        return jinja.read_text()
    js = model_dir / "chat_template.json"
    if js.is_file():
        return json.loads(js.read_text())["chat_template"]
    raise FileNotFoundError(f"{model_dir}: no chat template (tokenizer_config.json, "
                            "chat_template.jinja or chat_template.json)")


# ------------------------------------------------------------------ statistics.json
def stats_from_statistics(statistics: dict, tag: str, modality: str,
                          groups: list[str]) -> dict[str, list[float]]:
    """Per-dimension {min, max, mean, std, q01, q99} of `modality` (state | action): the
    groups' statistics concatenated in modality-key order."""
    if tag not in statistics:
        raise KeyError(f"{STATISTICS}: no entry for embodiment {tag!r}; have "
                       f"{sorted(statistics)}")
    per = statistics[tag].get(modality, {})
    out: dict[str, list[float]] = {}
    for stat in ("min", "max", "mean", "std", "q01", "q99"):
        values: list[float] = []
        for g in groups:
            if g not in per or stat not in per[g]:
                raise KeyError(f"{STATISTICS}: {tag}.{modality}.{g}.{stat} missing")
            values += [float(v) for v in np.asarray(per[g][stat], np.float64).reshape(-1)]
        out[stat] = values
    return out


def statistics_from_stats(stats: dict[str, list[float]], groups: list[tuple[str, int]]
                          ) -> dict[str, dict[str, list[float]]]:
    """The reverse: a flat per-dimension stats map split back into named groups."""
    out, lo = {}, 0
    for name, dim in groups:
        out[name] = {s: [float(v) for v in stats[s][lo:lo + dim]]
                     for s in ("min", "max", "mean", "std", "q01", "q99")}
        lo += dim
    return out


@dataclass
class Gr00tProcessor:
    """Text and images -> the backbone's batch (`input_ids`, `attention_mask`,
    `pixel_values`, `image_grid_thw`, `mm_token_type_ids`)."""

    tokenizer: Any
    template: str
    patch: PatchSpec
    image: ImageSettings = field(default_factory=ImageSettings)
    formalize: bool = True

    @classmethod
    def from_model_dir(cls, model_dir: str | Path, image: ImageSettings | None = None,
                       formalize: bool = True) -> Gr00tProcessor:
        model_dir = Path(model_dir)
        tok = load_tokenizer(model_dir)
        return cls(tok, chat_template(tok, model_dir), PatchSpec.from_model_dir(model_dir),
                   image or ImageSettings(), formalize)

    @property
    def image_token_id(self) -> int:
        return int(self.tokenizer.convert_tokens_to_ids(IMAGE_PAD))

    def prompt(self, instruction: str, n_images: int) -> str:
        text = formalize_language(instruction) if self.formalize else instruction
        content = [{"type": "image"} for _ in range(n_images)] + [{"type": "text", "text": text}]
        return self.tokenizer.apply_chat_template(
            [{"role": "user", "content": content}], chat_template=self.template, tokenize=False,
            add_generation_prompt=False)

    def frames(self, frames: np.ndarray, train: bool = False,
               rng: np.random.Generator | None = None) -> list[np.ndarray]:
        """(T, V, H, W, 3) uint8 of one sample -> its transformed frames, time-major; one crop
        position for all of them in training."""
        frames = np.asarray(frames)
        if frames.ndim == 4:
            frames = frames[None]
        if frames.ndim != 5 or frames.shape[-1] != 3:
            raise ValueError(f"frames: expected (T, V, H, W, 3) uint8, got {frames.shape}")
        rng = rng if rng is not None else (np.random.default_rng() if train else None)
        pos = (float(rng.random()), float(rng.random())) if train else None
        return [transform_image(frames[t, v], self.image, pos, rng if train else None)
                for t in range(frames.shape[0]) for v in range(frames.shape[1])]

    def __call__(self, instructions: list[str], frames: list[np.ndarray] | np.ndarray,
                 train: bool = False, rng: np.random.Generator | None = None
                 ) -> dict[str, torch.Tensor]:
        """instructions (B,), frames (B, T, V, H, W, 3) uint8 (or (B, V, H, W, 3)) -> the
        backbone's batch."""
        if len(instructions) != len(frames):
            raise ValueError(f"instructions ({len(instructions)}) and frames ({len(frames)}) "
                             "must be one per sample")
        texts, pixels, grids = [], [], []
        for text, sample in zip(instructions, frames, strict=True):
            imgs = self.frames(sample, train, rng)
            prompt = self.prompt(text, len(imgs))
            for img in imgs:
                pv, grid = patchify(img, self.patch)
                pixels.append(pv)
                grids.append(grid)
                n = int(grid.prod()) // self.patch.merge_size ** 2
                prompt = prompt.replace(IMAGE_PAD, "<|placeholder|>" * n, 1)
            texts.append(prompt.replace("<|placeholder|>", IMAGE_PAD))
        enc = self.tokenizer(texts, padding=True, return_tensors="pt")
        ids = enc["input_ids"]
        return {"input_ids": ids, "attention_mask": enc["attention_mask"],
                "pixel_values": torch.cat(pixels), "image_grid_thw": torch.stack(grids),
                "mm_token_type_ids": (ids == self.image_token_id).to(torch.int32)}
