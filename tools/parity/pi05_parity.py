"""Our pi0.5 (no_tactile) against LeRobot 0.6.1's PI05Policy, on one tiny checkpoint.

Run in the LeRobot reference venv with this checkout installed beside it
(`../shared/tools/lerobot-reference-venv`, then `VENV/bin/pip install --no-deps -e .`):

    VENV/bin/python tools/parity/pi05_parity.py [--write-fixture tests/fixtures/pi05_reference.npz]

The checkpoint is `make_tiny_pi05` in LeRobot's layout (fp32, so the comparison is exact
arithmetic, not rounding). LeRobot only knows the full-size variants, so its widths are
patched to the tiny ones for the run (its `get_gemma_config`, and the SigLIP sizes it forces);
its 257,152-row embeddings get our rows first (the prompt's ids are below our vocabulary).
Its own loading path (`_fix_pytorch_state_dict_keys`, the `model.` prefix, strict) fills it.

Compared on the same raw inputs (two prompts of different lengths, states with values below
-1 and above 1, two 64 x 48 views resized with padding, one empty camera slot):

- the prompt tokens and masks (LeRobot's state-tokenizer and tokenizer steps vs ours);
- the SigLIP inputs (LeRobot's `_preprocess_images` vs ours);
- the 10-step chunk from the same noise (`sample_actions` vs `predict_chunk`);
- the training loss from the same noise and times, and the gradients of the expert side.

With `--write-fixture`, the inputs and LeRobot's outputs go to an .npz that
`tests/test_pi05_parity.py` checks our code against in CI.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

VOCAB = 257_152  # LeRobot's PaliGemma and expert vocabularies


def lerobot_policy(empty_cameras: int):
    import lerobot.policies.pi05.modeling_pi05 as mp
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.pi05.configuration_pi05 import PI05Config
    from transformers import GemmaConfig, PaliGemmaConfig
    from transformers.models.siglip.configuration_siglip import SiglipVisionConfig

    from univlat.model.pi05.tiny import TINY_EXPERT, TINY_VISION, TINY_VLM

    def gemma(variant: str):
        s = TINY_VLM if variant == "gemma_2b" else TINY_EXPERT
        return mp.GemmaConfig(width=s.width, depth=s.depth, mlp_dim=s.mlp_dim,
                              num_heads=s.num_heads, num_kv_heads=s.num_kv_heads,
                              head_dim=s.head_dim)

    def paligemma() -> PaliGemmaConfig:
        v = TINY_VISION
        return PaliGemmaConfig(vision_config=dict(
            model_type="siglip_vision_model", hidden_size=v.hidden_size,
            num_hidden_layers=v.num_layers, num_attention_heads=v.num_heads,
            patch_size=v.patch_size, image_size=v.image_size, vision_use_head=False))

    pinned = {"intermediate_size": TINY_VISION.intermediate_size,
              "projection_dim": TINY_VLM.width}
    original = SiglipVisionConfig.__setattr__

    def pin(self, key, value):  # LeRobot forces So400m's sizes; keep the tiny ones
        original(self, key, pinned.get(key, value))

    mp.get_gemma_config = gemma
    mp.CONFIG_MAPPING = {"paligemma": paligemma, "gemma": GemmaConfig}
    size = TINY_VISION.image_size
    cfg = PI05Config(image_resolution=(size, size), device="cpu", dtype="float32",
                     empty_cameras=empty_cameras)
    cfg.input_features = {
        "observation.images.ego_view_left": PolicyFeature(FeatureType.VISUAL, (3, size, size)),
        "observation.images.ego_view_right": PolicyFeature(FeatureType.VISUAL,
                                                           (3, size, size)),
        "observation.state": PolicyFeature(FeatureType.STATE, (32,))}
    cfg.output_features = {"action": PolicyFeature(FeatureType.ACTION, (32,))}
    SiglipVisionConfig.__setattr__ = pin
    try:
        return mp.PI05Policy(cfg), cfg
    finally:
        SiglipVisionConfig.__setattr__ = original


def load_lerobot(policy, cfg, ckpt: Path) -> None:
    from safetensors.torch import load_file

    raw = load_file(str(ckpt / "model.safetensors"))
    fixed = policy._fix_pytorch_state_dict_keys(raw, cfg)
    state = {k if k.startswith("model.") else f"model.{k}": v for k, v in fixed.items()}
    target = policy.state_dict()
    for k, v in list(state.items()):  # our rows first, the rest of LeRobot's vocabulary zero
        if target[k].shape != v.shape and k.endswith(("embed_tokens.weight", "lm_head.weight")):
            full = torch.zeros(target[k].shape, dtype=v.dtype)
            full[: v.shape[0]] = v
            state[k] = full
    policy.load_state_dict(state, strict=True)


def inputs(seed: int = 5) -> dict:
    g = torch.Generator().manual_seed(seed)
    B = 2
    state = torch.rand(B, 32, generator=g) * 2.4 - 1.2  # some below -1, some above 1
    state[0, 0], state[1, 1] = -1.0, 0.9921875  # bin edges
    return {"instruction": ["Walk forward while you feel contact on your back, then stop!",
                            "hug_them\n"],
            "state": state,
            "images": torch.randint(0, 256, (B, 2, 3, 64, 48), generator=g, dtype=torch.uint8),
            "noise": torch.randn(B, 50, 32, generator=g),
            "action": torch.rand(B, 50, 32, generator=g) * 2 - 1,
            "time": torch.tensor([0.93, 0.21])}


def lerobot_tokens(cfg, tokenizer_dir: Path, x: dict) -> tuple[torch.Tensor, torch.Tensor]:
    from lerobot.lerobot_types import TransitionKey
    from lerobot.policies.pi05.processor_pi05 import Pi05PrepareStateTokenizerProcessorStep
    from lerobot.processor import TokenizerProcessorStep
    from lerobot.utils.constants import (
        OBS_LANGUAGE_ATTENTION_MASK,
        OBS_LANGUAGE_TOKENS,
        OBS_STATE,
    )
    from transformers import AutoTokenizer

    transition = {TransitionKey.OBSERVATION: {OBS_STATE: x["state"]},
                  TransitionKey.COMPLEMENTARY_DATA: {"task": list(x["instruction"])}}
    transition = Pi05PrepareStateTokenizerProcessorStep(max_state_dim=32)(transition)
    step = TokenizerProcessorStep(tokenizer=AutoTokenizer.from_pretrained(str(tokenizer_dir)),
                                  max_length=cfg.tokenizer_max_length, padding_side="right",
                                  padding="max_length")
    obs = step(transition)[TransitionKey.OBSERVATION]
    return obs[OBS_LANGUAGE_TOKENS], obs[OBS_LANGUAGE_ATTENTION_MASK]


def run(write_fixture: Path | None) -> int:
    from univlat.model.pi05.checkpoint import load_pi05
    from univlat.model.pi05.tiny import make_tiny_pi05

    torch.manual_seed(0)
    ckpt = make_tiny_pi05(Path(tempfile.mkdtemp()) / "tiny", "lerobot", seed=3,
                          dtype=torch.float32)
    ref, cfg = lerobot_policy(empty_cameras=1)
    load_lerobot(ref, cfg, ckpt)
    ours, report, _ = load_pi05(ckpt, "no_tactile", overrides={"pi05.empty_cameras": 1})
    x = inputs()
    # the prompt
    ref_ids, ref_mask = lerobot_tokens(cfg, ckpt / "tokenizer", x)
    proc = ours.backbone.processor(x["instruction"], x["state"], x["images"])
    ids_equal = torch.equal(ref_ids, proc["input_ids"]) and torch.equal(
        ref_mask.bool(), proc["attention_mask"])
    print(f"prompt tokens equal: {ids_equal} ({int(ref_mask.sum())} real tokens of "
          f"{ref_ids.numel()})")
    # the images
    batch = {f"observation.images.ego_view_{s}": x["images"][:, v].float() / 255.0
             for v, s in enumerate(("left", "right"))}
    ref_images, ref_img_masks = ref._preprocess_images(batch)
    ours_images = proc["pixel_values"]
    img_err = max(float((a - ours_images[:, i]).abs().max()) for i, a in enumerate(ref_images))
    masks_equal = torch.equal(torch.stack(ref_img_masks, 1), proc["image_slots"])
    print(f"SigLIP inputs max |diff| {img_err:.3e}, slot masks equal: {masks_equal}")
    # inference
    ref.eval()
    ours.eval()
    with torch.no_grad():
        ref_chunk = ref.model.sample_actions(ref_images, ref_img_masks, ref_ids, ref_mask,
                                             noise=x["noise"].clone())
    our_batch = {k: x[k] for k in ("instruction", "state", "images")}
    our_chunk = ours.predict_chunk(our_batch, noise=x["noise"].clone())
    chunk_err = float((ref_chunk - our_chunk).abs().max())
    print(f"10-step chunk max |diff| {chunk_err:.3e} (scale {float(ref_chunk.abs().max()):.3f})")
    # training: loss and the expert side's gradients
    ref.train()
    ours.train()
    ref_losses = ref.model.forward(ref_images, ref_img_masks, ref_ids, ref_mask,
                                   x["action"], x["noise"].clone(), x["time"])
    ref_loss = ref_losses.mean()
    ref_loss.backward()
    out = ours({**our_batch, "action": x["action"]}, noise=x["noise"].clone(), time=x["time"])
    out["loss_action"].backward()
    loss_err = float((ref_loss - out["loss_action"]).abs())
    print(f"training loss ref {float(ref_loss):.6f} ours {float(out['loss_action']):.6f} "
          f"|diff| {loss_err:.3e}")
    ref_grads = {n.removeprefix("model."): p.grad for n, p in ref.named_parameters()
                 if p.grad is not None and ("gemma_expert" in n or "_proj" in n.split(".")[1]
                                            or "time_mlp" in n)}
    from univlat.model.pi05.checkpoint import file_name
    from univlat.model.pi05.paligemma import vision_prefix

    vision = vision_prefix(ours.backbone.paligemma)
    our_grads = {file_name(n, vision): p.grad for n, p in ours.named_parameters()
                 if p.grad is not None}
    common = sorted(set(ref_grads) & set(our_grads))
    missing = sorted(set(our_grads) - set(ref_grads))
    grad_err = max(float((ref_grads[n] - our_grads[n]).abs().max()) for n in common)
    grad_scale = max(float(ref_grads[n].abs().max()) for n in common)
    print(f"gradients: {len(common)} tensors compared, max |diff| {grad_err:.3e} "
          f"(scale {grad_scale:.3e}); ours without a LeRobot counterpart: {missing[:4]}")
    ok = (ids_equal and masks_equal and img_err < 1e-6 and chunk_err < 1e-4
          and loss_err < 1e-5 and grad_err < 1e-5 and not missing)
    if write_fixture is not None:
        write_fixture.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(
            write_fixture, weights_seed=3, state=x["state"].numpy(),
            images=x["images"].numpy(), noise=x["noise"].numpy(), action=x["action"].numpy(),
            time=x["time"].numpy(), instruction=np.array(x["instruction"]),
            input_ids=ref_ids.numpy(), attention_mask=ref_mask.numpy(),
            pixel_values=torch.stack(ref_images, 1).numpy().astype(np.float32),
            chunk=ref_chunk.numpy(), loss=ref_loss.detach().numpy(),
            grad_names=np.array(common),
            grad_norms=np.array([float(ref_grads[n].norm()) for n in common]),
            reference=np.array(f"lerobot 0.6.1 PI05Policy, torch {torch.__version__}"))
        digest = hashlib.sha256(write_fixture.read_bytes()).hexdigest()[:12]
        print(f"wrote {write_fixture} ({digest})")
    print(f"loaded {len(report.loaded)} tensors, ignored {sorted(report.ignored)}")
    print("PARITY OK" if ok else "PARITY FAILED")
    return 0 if ok else 1


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--write-fixture", type=Path, default=None)
    sys.exit(run(ap.parse_args().write_fixture))
