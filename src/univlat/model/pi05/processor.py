"""pi0.5's inputs: the prompt with the state as text, the PaliGemma tokenizer, the images.

One implementation for training, the server and the simulator:

- the state, normalised to [-1, 1] (q01/q99, unclipped, as upstream), is cut into 256 bins and
  written into the prompt: `"Task: <instruction>, State: 12 200 ...;\\nAction: "` (the
  instruction stripped, `_` and newlines to spaces);
- the prompt is tokenized with the PaliGemma tokenizer (BOS first), padded on the right and
  truncated to `max_token_len` (200), with its attention mask;
- each view is resized to 224 x 224 keeping its aspect ratio (bilinear, no antialiasing),
  padded centred with black, and mapped to [-1, 1]; image slots beyond the views (the
  checkpoint's `empty_cameras`) are -1 everywhere and masked out.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

log = logging.getLogger(__name__)

STATE_BINS = 256


def discretize_state(state: np.ndarray) -> np.ndarray:
    """(B, D) normalised state -> int bins: np.digitize on 256 equal bins over [-1, 1], minus 1
    (below -1 gives -1; above 1 gives 255), as openpi's tokenizer does."""
    edges = np.linspace(-1, 1, STATE_BINS + 1)[:-1]
    return np.digitize(np.asarray(state), bins=edges) - 1


def clean_instruction(text: str) -> str:
    return text.strip().replace("_", " ").replace("\n", " ")


def prompts(instructions: Sequence[str], state: np.ndarray | None) -> list[str]:
    """pi0.5's prompt per sample; without `state` (discrete_state_input off) the instruction
    alone, as openpi writes it."""
    if state is None:
        return [f"{clean_instruction(t)}\n" for t in instructions]
    bins = discretize_state(state)
    return [f"Task: {clean_instruction(t)}, State: {' '.join(map(str, b))};\nAction: "
            for t, b in zip(instructions, bins, strict=True)]


def resize_with_pad(images: torch.Tensor, size: int) -> torch.Tensor:
    """(N, 3, H, W) float in [0, 1] -> (N, 3, size, size): scaled to fit, padded centred with 0."""
    height, width = images.shape[-2:]
    if height == size and width == size:
        return images
    ratio = max(width / size, height / size)
    h, w = int(height / ratio), int(width / ratio)
    out = F.interpolate(images, size=(h, w), mode="bilinear", align_corners=False)
    out = out.clamp(0.0, 1.0)
    top, left = (size - h) // 2, (size - w) // 2
    return F.pad(out, (left, size - w - left, top, size - h - top), value=0.0)


def prepare_images(images: torch.Tensor, size: int, empty_slots: int = 0,
                   view_mask: torch.Tensor | None = None
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, V, 3, H, W) uint8 (or float in [0, 1]) -> SigLIP's input (B, V + empty, 3, size,
    size) in [-1, 1] and the slot mask (B, V + empty) bool."""
    B, V = images.shape[:2]
    x = images.float() / 255.0 if images.dtype == torch.uint8 else images.float()
    x = resize_with_pad(x.flatten(0, 1), size).view(B, V, 3, size, size) * 2.0 - 1.0
    mask = (torch.ones(B, V, dtype=torch.bool, device=x.device) if view_mask is None
            else view_mask.to(x.device).bool())
    if empty_slots:
        x = torch.cat([x, torch.full((B, empty_slots, 3, size, size), -1.0, device=x.device)],
                      dim=1)
        mask = torch.cat([mask, torch.zeros(B, empty_slots, dtype=torch.bool,
                                            device=x.device)], dim=1)
    return x, mask


class Pi05Processor:
    """Raw instruction, normalised state and uint8 views -> the prefix's inputs."""

    def __init__(self, tokenizer: Any, max_len: int = 200, image_size: int = 224,
                 discrete_state: bool = True, empty_cameras: int = 0) -> None:
        self.tokenizer = tokenizer
        self.max_len = max_len
        self.image_size = image_size
        self.discrete_state = discrete_state
        self.empty_cameras = empty_cameras
        self._warned_truncation = False

    @classmethod
    def from_pretrained(cls, tokenizer_dir: str | Path, **kwargs: Any) -> Pi05Processor:
        return cls(load_tokenizer(Path(tokenizer_dir)), **kwargs)

    def tokenize(self, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """-> ids (B, L) long, mask (B, L) bool (L = max_len)."""
        out = self.tokenizer(texts, max_length=self.max_len, truncation=True,
                             padding="max_length", padding_side="right", return_tensors="pt")
        if not self._warned_truncation:
            full = self.tokenizer(texts, add_special_tokens=True)["input_ids"]
            longest = max(len(ids) for ids in full)
            if longest > self.max_len:
                log.warning("pi0.5 prompt of %d tokens truncated to %d: the end of the state "
                            "and the 'Action:' cue are cut (raise pi05.max_token_len)",
                            longest, self.max_len)
                self._warned_truncation = True
        return out["input_ids"].long(), out["attention_mask"].bool()

    def __call__(self, instructions: Sequence[str], state: torch.Tensor | np.ndarray | None,
                 images: torch.Tensor, view_mask: torch.Tensor | None = None
                 ) -> dict[str, torch.Tensor]:
        if self.discrete_state and state is None:
            raise KeyError("batch: pi0.5 writes the state into its prompt; 'state' is missing")
        st = None
        if self.discrete_state:
            st = state.detach().float().cpu().numpy() if isinstance(state, torch.Tensor) \
                else np.asarray(state, np.float32)
        ids, mask = self.tokenize(prompts(instructions, st))
        pixels, slots = prepare_images(images, self.image_size, self.empty_cameras, view_mask)
        return {"input_ids": ids, "attention_mask": mask, "pixel_values": pixels,
                "image_slots": slots}


def load_tokenizer(path: Path):
    """The PaliGemma tokenizer from a directory (tokenizer.json / tokenizer_config.json)."""
    try:
        from transformers import AutoTokenizer
    except ImportError as err:
        raise ImportError("pi0.5 needs transformers: pip install 'univlat[pi05]'") from err
    return AutoTokenizer.from_pretrained(str(path))
