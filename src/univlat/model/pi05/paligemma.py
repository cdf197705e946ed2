"""pi0.5's prefix: PaliGemma (SigLIP, the projector, Gemma 2B) from transformers, frozen.

The prefix is every view's 256 SigLIP tokens (projected to the LLM width, unscaled) then the
prompt's token embeddings (scaled by sqrt(width), as Gemma's embedding does), attending
bidirectionally among its real tokens. It never attends to the suffix, so one pass gives each
layer's keys and values for the action expert (`PrefixOutput.kv`), the per-view image
embeddings (the frozen visual target) and the final-normed prefix features.

The layer loop is ours, over transformers' own submodules (norms, projections, MLPs), so the
keys and values come out directly and the numbers do not depend on the transformers
release's attention plumbing.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from univlat.config import BackboneConfig, Pi05Config
from univlat.model.pi05.attention import apply_rope, attend, block_mask, rope_cos_sin
from univlat.model.pi05.processor import Pi05Processor, prepare_images

PROCESSED_KEYS = ("input_ids", "attention_mask", "pixel_values", "image_slots")


@dataclass
class PrefixOutput:
    kv: list[tuple[torch.Tensor, torch.Tensor]]  # per layer (B, KV, P, D), rotary applied
    pad: torch.Tensor  # (B, P) bool, True = real token
    features: torch.Tensor  # (B, P, D_vlm) final-normed prefix
    image_embeds: torch.Tensor  # (B, slots, 256, D_vlm) projected SigLIP tokens
    image_slots: torch.Tensor  # (B, slots) bool
    visual_latent: torch.Tensor  # (B, D_vlm) mean image embedding over the real views

    @property
    def mask(self) -> torch.Tensor:
        return self.pad


def paligemma_config(p: Pi05Config) -> Any:
    """transformers' PaliGemmaConfig for these widths (what openpi and LeRobot build)."""
    from transformers import PaliGemmaConfig

    v, g = p.vision, p.vlm
    return PaliGemmaConfig(
        text_config=dict(model_type="gemma", hidden_size=g.width, intermediate_size=g.mlp_dim,
                         num_attention_heads=g.num_heads, num_key_value_heads=g.num_kv_heads,
                         head_dim=g.head_dim, num_hidden_layers=g.depth,
                         vocab_size=p.vocab_size, hidden_activation="gelu_pytorch_tanh",
                         rms_norm_eps=p.rms_norm_eps, rope_theta=p.rope_theta),
        vision_config=dict(model_type="siglip_vision_model", hidden_size=v.hidden_size,
                           intermediate_size=v.intermediate_size,
                           num_hidden_layers=v.num_layers, num_attention_heads=v.num_heads,
                           patch_size=v.patch_size, image_size=v.image_size,
                           projection_dim=g.width, vision_use_head=False),
        image_token_index=p.vocab_size, vocab_size=p.vocab_size, projection_dim=g.width)


def build_paligemma(p: Pi05Config, dtype: torch.dtype = torch.float32) -> nn.Module:
    """The model on the current default device (use `torch.device("meta")` to build it empty);
    the LM head is tied to the token embedding."""
    try:
        from transformers import PaliGemmaForConditionalGeneration
    except ImportError as err:
        raise ImportError("pi0.5 needs transformers: pip install 'univlat[pi05]'") from err
    model = PaliGemmaForConditionalGeneration(paligemma_config(p))
    return model.to(dtype)


def vision_prefix(model: nn.Module) -> str:
    """Where the SigLIP tower's own modules sit under `model.vision_tower`: releases before
    5.27 nest them in `vision_model.`, later ones do not (the file keeps the nested names)."""
    tower = model.model.vision_tower
    return "vision_model." if hasattr(tower, "vision_model") else ""


class PaliGemmaBackbone(nn.Module):
    """The frozen PaliGemma prefix and its processor (`Pi05Processor`)."""

    frozen_prefixes: tuple[str, ...] = ()  # released layout: the VLM is saved in full
    tied_keys = ("paligemma.lm_head.weight",)  # the token embedding, saved once
    input_keys = ("instruction|input_ids", "images|pixel_values")
    needs_raw_frames = True

    def __init__(self, cfg: BackboneConfig, pi05: Pi05Config, model: nn.Module,
                 processor: Pi05Processor | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        self.pi05 = pi05
        self.paligemma = model
        self.processor = processor
        self.paligemma.requires_grad_(False)
        self.paligemma.eval()

    @property
    def hidden_size(self) -> int:
        return self.pi05.vlm.width

    @property
    def visual_latent_dim(self) -> int:
        return self.pi05.vlm.width

    @property
    def language_model(self) -> nn.Module:
        return self.paligemma.model.language_model

    def train(self, mode: bool = True) -> PaliGemmaBackbone:
        super().train(mode)
        self.paligemma.eval()  # frozen: no dropout, whatever the trainer asks
        return self

    def cache_identity(self) -> str:
        v, g = self.pi05.vision, self.pi05.vlm
        return f"paligemma:{v.hidden_size}x{v.num_layers}:{g.width}x{g.depth}"

    # -- inputs ---------------------------------------------------------------------------------
    def processed(self, batch: dict) -> dict[str, torch.Tensor]:
        """The batch's processed inputs, or the processor's output for raw ones (instruction,
        normalised state, images (B, V, 3, H, W))."""
        if all(k in batch for k in PROCESSED_KEYS):
            return {k: batch[k] for k in PROCESSED_KEYS}
        if self.processor is None or "images" not in batch or "instruction" not in batch:
            raise KeyError(f"batch: the PaliGemma prefix needs {list(PROCESSED_KEYS)} (a "
                           "Pi05Processor's output) or 'instruction' + 'images' (+ 'state') "
                           f"with a processor attached; got keys {sorted(batch)}")
        return self.processor(list(batch["instruction"]), batch.get("state"), batch["images"],
                              batch.get("image_mask"))

    # -- the prefix -----------------------------------------------------------------------------
    def image_embeddings(self, pixels: torch.Tensor) -> torch.Tensor:
        """(N, 3, S, S) in [-1, 1] -> (N, 256, D_vlm): SigLIP, then the projector."""
        tower = self.paligemma.model.vision_tower
        dtype = self.paligemma.model.multi_modal_projector.linear.weight.dtype
        hidden = tower(pixel_values=pixels.to(dtype)).last_hidden_state
        return self.paligemma.model.multi_modal_projector(hidden)

    @torch.no_grad()
    def forward(self, batch: dict) -> PrefixOutput:
        inputs = self.processed(batch)
        lm = self.language_model
        device = lm.embed_tokens.weight.device
        ids = inputs["input_ids"].to(device)
        pixels = inputs["pixel_values"].to(device)  # (B, slots, 3, S, S)
        slots = inputs["image_slots"].to(device).bool()
        B, V = pixels.shape[:2]
        img = self.image_embeddings(pixels.flatten(0, 1))
        img = img.view(B, V, *img.shape[1:])  # (B, V, 256, D)
        tokens = lm.embed_tokens(ids)  # scaled by sqrt(width) in the embedding's dtype
        x = torch.cat([img.flatten(1, 2).to(tokens.dtype), tokens], dim=1)
        pad = torch.cat([slots[:, :, None].expand(B, V, img.shape[2]).flatten(1),
                         inputs["attention_mask"].to(device).bool()], dim=1)
        allowed = block_mask(pad, torch.zeros_like(pad, dtype=torch.long))
        positions = torch.cumsum(pad.long(), dim=1) - 1
        g = self.pi05.vlm
        cos, sin = rope_cos_sin(positions, g.head_dim, self.pi05.rope_theta, x.dtype)
        kv = []
        for layer in lm.layers:
            h = layer.input_layernorm(x)
            attn = layer.self_attn
            q = attn.q_proj(h).view(B, -1, g.num_heads, g.head_dim).transpose(1, 2)
            k = attn.k_proj(h).view(B, -1, g.num_kv_heads, g.head_dim).transpose(1, 2)
            v = attn.v_proj(h).view(B, -1, g.num_kv_heads, g.head_dim).transpose(1, 2)
            q, k = apply_rope(q, cos, sin), apply_rope(k, cos, sin)
            kv.append((k, v))
            x = x + attn.o_proj(attend(q, k, v, allowed))
            x = x + layer.mlp(layer.post_attention_layernorm(x))
        w = slots.to(img.dtype)[:, :, None]
        per_view = img.float().mean(2)  # (B, V, D)
        latent = (per_view * w).sum(1) / w.sum(1).clamp_min(1.0)
        return PrefixOutput(kv=kv, pad=pad, features=lm.norm(x), image_embeds=img,
                            image_slots=slots, visual_latent=latent.float())

    @torch.no_grad()
    def encode_visual_latents(self, frames: Any, batch_images: int = 32) -> torch.Tensor:
        """Frames (N, V, H, W, 3) uint8 -> (N, D_vlm): each view resized with padding, SigLIP and
        the projector, the mean over its 256 tokens, then the mean over views (the visual
        predictor's target for a future frame; frozen, so computed once per frame)."""
        frames = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 1, 4, 2, 3)
        N, V = frames.shape[:2]
        device = self.language_model.embed_tokens.weight.device
        size = self.pi05.vision.image_size
        out = []
        flat = frames.flatten(0, 1)
        for lo in range(0, len(flat), batch_images):
            pix, _ = prepare_images(flat[lo:lo + batch_images, None], size)
            out.append(self.image_embeddings(pix[:, 0].to(device)).float().mean(1).cpu())
        return torch.cat(out).view(N, V, -1).mean(1)
