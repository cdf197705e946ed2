"""Cost of the tactile pathway and of tactile-anchored prediction, measured side by side.

At the `gr00t` preset widths (DiT 1536 = 32 x 48, VL 2048, tactile 1536, predictors of the
appendix) with a few DiT layers, on CPU: training-step time of univlat / tactile_no_pred /
no_tactile, and chunk-prediction latency with and without the tactile pathway. Variants are
interleaved round by round so machine noise hits them alike; ratios use the fastest of the
rounds (the least disturbed run; noise only ever adds time), medians are printed beside them.

    python benchmarks/bench_policy.py [--layers 4] [--deploy-layers 32] [--batch 4] [--rounds 7]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from univlat.config import make_config
from univlat.model.policy import UniVLaTPolicy


def make_batch(cfg, B: int, views: int, patches: int) -> dict:
    K, T, F = cfg.prediction.horizon, cfg.tactile.history, cfg.tactile.feature_dim
    D = cfg.backbone.toy_image_dim
    return {
        "instruction": ["walk forward while you feel continuous contact or pushing on your back "
                        "and stop when the contact is released"] * B,
        "image_features": torch.randn(B, views, patches, D),  # frozen-encoder cache, as in training
        "image_mask": torch.ones(B, views, dtype=torch.bool),
        "state": torch.randn(B, cfg.state_dim),
        "tactile": torch.rand(B, T, F),
        "action": torch.rand(B, cfg.head.action_horizon, cfg.action_dim) * 2 - 1,
        "action_is_pad": torch.zeros(B, cfg.head.action_horizon, dtype=torch.bool),
        "tactile_future": torch.rand(B, K, F),
        "state_future": torch.randn(B, K, cfg.state_dim),
        "visual_future_latent": torch.randn(B, K, D),
        "future_is_pad": torch.zeros(B, K, dtype=torch.bool),
    }


def build(variant: str, layers: int, inference_only: bool = False) -> UniVLaTPolicy:
    cfg = make_config("gr00t", variant, **{
        "backbone.kind": "toy", "backbone.toy_image_dim": 2048, "backbone.toy_text_dim": 384,
        "head.num_layers": layers, "head.vl_self_attention_layers": 1, "head.dropout": 0.0,
        # one embodiment row instead of 32: same compute, 1/32 of the projector memory
        "head.num_embodiments": 1, "head.embodiment_id": 0})
    torch.manual_seed(0)
    return UniVLaTPolicy(cfg, inference_only=inference_only)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--layers", type=int, default=4, help="DiT layers for training steps")
    ap.add_argument("--deploy-layers", type=int, default=32,
                    help="DiT layers for chunk prediction (the released N1.7 depth is 32)")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--views", type=int, default=2)
    ap.add_argument("--patches", type=int, default=64, help="VL image tokens per view")
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    variants = ("no_tactile", "tactile_no_pred", "univlat")
    train = {}
    for v in variants:
        model = build(v, args.layers).train()
        opt = torch.optim.AdamW(model.trainable_parameters(), lr=1e-4)
        train[v] = (model, opt, make_batch(model.cfg, args.batch, args.views, args.patches))
    deploy = {v: build(v, args.deploy_layers, inference_only=True).eval()
              for v in ("no_tactile", "tactile_no_pred")}
    deploy_batch = {v: make_batch(m.cfg, 1, args.views, args.patches) for v, m in deploy.items()}

    def train_step(v: str) -> float:
        model, opt, batch = train[v]
        t = time.perf_counter()
        model(batch)["loss"].backward()
        torch.nn.utils.clip_grad_norm_(model.trainable_parameters(), 1.0)
        opt.step()
        opt.zero_grad(set_to_none=True)
        model.update_teachers()
        return time.perf_counter() - t

    def chunk(v: str) -> float:
        t = time.perf_counter()
        deploy[v].predict_chunk(deploy_batch[v])
        return time.perf_counter() - t

    for v in variants:  # warm-up
        train_step(v)
    for v in deploy:
        chunk(v)
    step_t = {v: [] for v in variants}
    chunk_t = {v: [] for v in deploy}
    for _ in range(args.rounds):
        for v in variants:
            step_t[v].append(train_step(v))
        for v in deploy:
            for _ in range(3):
                chunk_t[v].append(chunk(v))
    med = {v: min(ts) for v, ts in step_t.items()}
    cmed = {v: min(ts) for v, ts in chunk_t.items()}
    smed = {v: round(statistics.median(ts), 4) for v, ts in step_t.items()}
    scmed = {v: round(statistics.median(ts), 4) for v, ts in chunk_t.items()}
    print(f"gr00t widths, {args.layers} DiT layers, batch {args.batch}, "
          f"{args.views}x{args.patches} image tokens, {torch.get_num_threads()} threads, "
          f"{args.rounds} rounds")
    print("training step, fastest (s):", {v: round(t, 4) for v, t in med.items()},
          "median:", smed)
    print(f"  univlat / no_tactile      = {med['univlat'] / med['no_tactile']:.3f}  (goal <= 1.15)")
    print(f"  univlat / tactile_no_pred = {med['univlat'] / med['tactile_no_pred']:.3f}  "
          "(goal <= 1.05)")
    print(f"  tactile_no_pred / no_tactile = {med['tactile_no_pred'] / med['no_tactile']:.3f}")
    print(f"chunk prediction, {args.deploy_layers} DiT layers, batch 1, 4 Euler steps, "
          "fastest (s):",
          {v: round(t, 4) for v, t in cmed.items()}, "median:", scmed)
    print(f"  with tactile / without = {cmed['tactile_no_pred'] / cmed['no_tactile']:.3f}  "
          "(goal <= 1.05)")


if __name__ == "__main__":
    main()
