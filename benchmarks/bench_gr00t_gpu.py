"""GR00T N1.7 at full size on a GPU, with the tactile pathway: chunk latency and training memory.

The policy (the released config.json and Cosmos-Reason2's Qwen3-VL layout, random weights,
bf16, the univlat variant: tactile pathway and predictors) is built on the meta device and
materialised once on the GPU. Inputs are processor outputs (2 views at 256 x 256 = 128 image
tokens, a 20-token instruction), so the CPU processor is not timed.

- chunk latency: `predict_chunk` with no_tactile and univlat weights, interleaved, median of
  `--calls` (4 Euler steps; the VL features and the cross-attention keys/values computed once);
- training step at `--batch 8`: forward, backward, AdamW step on the trainable parameters
  (fp32 master weights, bf16 autocast), peak CUDA memory.

usage: python benchmarks/bench_gr00t_gpu.py [--calls 20] [--batch 8] [--tiny] [--device cuda]
(`--tiny` runs the same code on the tiny checkpoint's widths, e.g. on a CPU, as a check.)
"""

from __future__ import annotations

import argparse
import copy
import tempfile
from pathlib import Path

import torch


def build(variant: str, device: torch.device, tiny: bool, dtype: torch.dtype):
    from univlat.model.action_head import FlowMatchingActionHead
    from univlat.model.gr00t.release import RELEASED_CONFIG, policy_config
    from univlat.model.gr00t.tiny import (
        RELEASED_QWEN3VL,
        TINY_QWEN3VL,
        TINY_RELEASE,
        write_tiny_qwen3vl,
    )
    from univlat.model.policy import UniVLaTPolicy
    from univlat.model.qwen3vl_backbone import Qwen3VLBackbone, build_qwen3vl, rebuild_rope

    release = copy.deepcopy(TINY_RELEASE if tiny else RELEASED_CONFIG)
    qdir = write_tiny_qwen3vl(Path(tempfile.mkdtemp()) / "qwen",
                              TINY_QWEN3VL if tiny else RELEASED_QWEN3VL)
    cfg = policy_config(release, variant, **{"backbone.model_name": str(qdir)})
    with torch.device("meta"):
        qwen = build_qwen3vl(qdir, cfg.backbone.select_layer, dtype)
        head = FlowMatchingActionHead(cfg.head)
    qwen.to_empty(device=device)
    head.to_empty(device=device)
    with torch.no_grad():
        for p in [*qwen.parameters(), *head.parameters()]:
            p.normal_(0, 0.02)
    qwen.lm_head.weight = qwen.model.language_model.embed_tokens.weight
    rebuild_rope(qwen, device)
    policy = UniVLaTPolicy(cfg, backbone=Qwen3VLBackbone(cfg.backbone, qwen), action_head=head)
    tokens = {"image": int(qwen.config.image_token_id),
              "start": int(qwen.config.vision_start_token_id),
              "end": int(qwen.config.vision_end_token_id)}
    return policy.to(device), tokens, cfg


def inputs(B: int, tokens: dict[str, int], cfg, device: torch.device,
           with_targets: bool) -> dict:
    """Processor-shaped inputs: per view `<vision_start> 64 x <image_pad> <vision_end>`, then
    20 text tokens; 256 patches (16 x 16 grid, merged 2 x 2 into 64 tokens) per view."""
    g = torch.Generator().manual_seed(0)
    view = [tokens["start"], *[tokens["image"]] * 64, tokens["end"]]
    text = torch.randint(0, 256, (B, 20), generator=g)
    ids = torch.cat([torch.tensor(view * 2).expand(B, -1), text], dim=1)
    pixel = torch.randn(B * 2 * 256, 3 * 2 * 16 * 16, generator=g)
    batch = {"input_ids": ids, "attention_mask": torch.ones_like(ids),
             "pixel_values": pixel, "image_grid_thw": torch.tensor([[1, 16, 16]] * (2 * B)),
             "state": torch.randn(B, cfg.state_dim, generator=g),
             "tactile": torch.rand(B, 4, cfg.tactile.feature_dim, generator=g)}
    if with_targets:
        K = cfg.prediction.horizon
        batch.update(action=torch.rand(B, 40, cfg.action_dim, generator=g) * 2 - 1,
                     tactile_future=torch.rand(B, K, cfg.tactile.feature_dim, generator=g),
                     state_future=torch.randn(B, K, cfg.state_dim, generator=g),
                     visual_future_latent=torch.randn(B, K, cfg.head.backbone_embedding_dim,
                                                      generator=g))
    return {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


def main() -> None:
    from touch_cost import chunk_latencies, report_training, training_step_peak

    from univlat.train.trainer import parameter_groups

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--calls", type=int, default=20)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--tiny", action="store_true")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = ap.parse_args()
    device = torch.device(args.device)
    dtype = torch.bfloat16 if device.type == "cuda" else torch.float32
    card = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU"
    policies, made = {}, {}
    for variant in ("no_tactile", "univlat"):
        policy, *made[variant] = build(variant, device, args.tiny, dtype)
        policy.action_head.to(dtype)
        if policy.tactile is not None:
            policy.tactile.to(dtype)
        policies[variant] = policy.eval()
    lat = chunk_latencies(policies, lambda v: inputs(1, *made[v], device, False), args.calls,
                          device)
    print(f"## GR00T N1.7 {'tiny' if args.tiny else 'full size'}, random weights, {card}, "
          f"{dtype}")
    for variant, ms in lat.items():
        print(f"chunk latency {variant}: median {ms:.1f} ms (4 Euler steps, {args.calls} calls)")
    del policies
    policy, tokens, cfg = build("univlat", device, args.tiny, dtype)
    opt = torch.optim.AdamW(parameter_groups(policy, 1e-5), lr=1e-4)
    peak, loss = training_step_peak(policy, inputs(args.batch, tokens, cfg, device, True), opt,
                                    device)
    report_training(policy, peak, loss, args.batch)


if __name__ == "__main__":
    main()
