"""pi0.5 at full size on a GPU, with the tactile pathway: chunk latency and training memory.

The policy (PaliGemma: SigLIP So400m/14 at 224 px + Gemma 2B; the Gemma 300M expert; the G1's
interface, 40 x 64 motion tokens; random weights, bf16) is built on the meta device and
materialised once on the GPU. Inputs are processor outputs (2 views, a 200-token prompt), so
the CPU tokenizer is not timed.

- chunk latency: `predict_chunk` with no_tactile and univlat weights, interleaved, median of
  `--calls` (10 Euler steps; the prefix's keys and values computed once);
- training step at `--batch 8`: forward, backward, AdamW step on the trainable parameters
  (fp32 master weights for the expert, bf16 autocast, the VLM frozen in bf16), peak CUDA
  memory.

usage: python benchmarks/bench_pi05_gpu.py [--calls 20] [--batch 8] [--tiny] [--device cuda]
(`--tiny` runs the same code at the tiny checkpoint's widths, e.g. on a CPU, as a check.)
"""

from __future__ import annotations

import argparse
import dataclasses

import torch


def build(variant: str, device: torch.device, tiny: bool, dtype: torch.dtype):
    from univlat.config import make_config
    from univlat.model.pi05.checkpoint import rebuild_buffers
    from univlat.model.pi05.paligemma import PaliGemmaBackbone, build_paligemma
    from univlat.model.pi05.policy import Pi05ActionExpert, Pi05Policy
    from univlat.model.pi05.tiny import TINY_EXPERT, TINY_VISION, TINY_VLM

    sizes = {}
    if tiny:
        sizes = {"pi05.vlm": dataclasses.asdict(TINY_VLM),
                 "pi05.expert": dataclasses.asdict(TINY_EXPERT),
                 "pi05.vision": dataclasses.asdict(TINY_VISION), "pi05.vocab_size": 384,
                 "tactile.region_hidden_dim": 48, "tactile.temporal_dim": 48,
                 "tactile.temporal_ff_dim": 96, "prediction.hidden_dim": 48}
    cfg = make_config("pi05", variant, **sizes)
    with torch.device("meta"):
        vlm = build_paligemma(cfg.pi05, dtype)
        expert = Pi05ActionExpert(cfg)
    for module in (vlm, expert):
        module.to_empty(device=device)
        with torch.no_grad():
            for p in module.parameters():
                p.normal_(0, 0.02)
    vlm.lm_head.weight = vlm.model.language_model.embed_tokens.weight
    rebuild_buffers(vlm, device)
    policy = Pi05Policy(cfg, PaliGemmaBackbone(cfg.backbone, cfg.pi05, vlm),
                        action_expert=expert)
    return policy.to(device), cfg


def inputs(B: int, cfg, device: torch.device, with_targets: bool) -> dict:
    g = torch.Generator().manual_seed(0)
    S, L = cfg.pi05.vision.image_size, 200
    ids = torch.randint(4, min(cfg.pi05.vocab_size, 256_000), (B, L), generator=g)
    batch = {"input_ids": ids, "attention_mask": torch.ones(B, L, dtype=torch.bool),
             "pixel_values": torch.rand(B, 2, 3, S, S, generator=g) * 2 - 1,
             "image_slots": torch.ones(B, 2, dtype=torch.bool),
             "state": torch.rand(B, cfg.state_dim, generator=g) * 2 - 1,
             "tactile": torch.rand(B, 4, cfg.tactile.feature_dim, generator=g)}
    if with_targets:
        K = cfg.prediction.horizon
        batch.update(action=torch.rand(B, 40, cfg.action_dim, generator=g) * 2 - 1,
                     tactile_future=torch.rand(B, K, cfg.tactile.feature_dim, generator=g),
                     state_future=torch.rand(B, K, cfg.state_dim, generator=g),
                     visual_future_latent=torch.randn(B, K, cfg.pi05.vlm.width, generator=g))
    return {k: v.to(device) for k, v in batch.items()}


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
    policies, cfgs = {}, {}
    for variant in ("no_tactile", "univlat"):
        policy, cfgs[variant] = build(variant, device, args.tiny, dtype)
        policy.action_expert.to(dtype)
        if policy.tactile is not None:
            policy.tactile.to(dtype)
        policies[variant] = policy.eval()
    lat = chunk_latencies(policies, lambda v: inputs(1, cfgs[v], device, False), args.calls,
                          device)
    print(f"## pi0.5 {'tiny' if args.tiny else 'full size'}, random weights, {card}, {dtype}")
    for variant, ms in lat.items():
        print(f"chunk latency {variant}: median {ms:.1f} ms (10 Euler steps, {args.calls} calls)")
    del policies
    policy, cfg = build("univlat", device, args.tiny, dtype)
    opt = torch.optim.AdamW(parameter_groups(policy, 1e-10, decay_all=True), lr=5e-5)
    peak, loss = training_step_peak(policy, inputs(args.batch, cfg, device, True), opt, device)
    report_training(policy, peak, loss, args.batch)


if __name__ == "__main__":
    main()
