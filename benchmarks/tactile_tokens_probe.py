"""Does a trained policy's tactile pathway tell touched frames from untouched ones?

Replays recorded episodes through the policy exactly as `open_loop_fit.py` does (the closed-loop
controller fed the recorded observations) and keeps the tactile tokens (B, N, W) of every
predicted chunk, pooled over the N tokens. Printed:

- the collapse monitors training logs for the prediction variants (mean off-diagonal cosine of
  the pooled tokens, per-dimension std of their unit vectors), here for any tactile variant, so
  Tactile w/o Prediction can be set beside the others;
- touch separation: the distance between the mean token of touched chunks and of untouched
  ones, over the mean distance of a token to its own class mean. Touched: between the
  recording's press and release events where the task logs them (Back-Tap); elsewhere, the
  task's contact skin (`univlat.eval.contact.CONTACT_DEVICES`: Sweeping's and Cleanup's left
  sleeve, Hugging's torso) reading at least `TOUCH_COUNTS` above its baseline on some taxel
  at the chunk's first frame. Near 0: the pathway carries no sign of touch, and the policy
  cannot act on it.

    python benchmarks/tactile_tokens_probe.py CHECKPOINT DATASET [--episodes 2] [--execute 16]
"""

from __future__ import annotations

import numpy as np

from univlat.sim.touch_audit import TOUCH_COUNTS  # what a felt touch is, as `sim touch` counts


def tokens_and_touch(checkpoint: str, data: str, episode: int, execute: int
                     ) -> tuple[np.ndarray, np.ndarray]:
    """(chunks, W) pooled tactile tokens and (chunks,) whether the robot was being touched when
    each chunk was predicted."""
    import inspect
    import json
    from pathlib import Path
    from unittest import mock

    import torch
    from open_loop_fit import replay  # the sibling benchmark script

    from univlat.model.inference import ChunkPredictor
    from univlat.sim.policy_control import PolicyController

    tokens: list[np.ndarray] = []
    real = ChunkPredictor.from_checkpoint

    def with_hook(*a, **kw):
        pred = real(*a, **kw)
        if pred.policy.tactile is None:
            raise SystemExit(f"{checkpoint}: a variant without the tactile pathway")
        pred.policy.tactile.register_forward_hook(
            lambda _m, _i, out: tokens.append(out.detach().float().mean(1).cpu().numpy()))
        return pred

    with mock.patch.object(ChunkPredictor, "from_checkpoint", side_effect=with_hook), \
            torch.no_grad():
        replay(checkpoint, data, episode, execute)
    z = np.concatenate(tokens)
    meta = json.loads((Path(data) / "meta" / "sim_recording.json").read_text())
    fps = json.loads((Path(data) / "meta" / "info.json").read_text())["fps"]
    # the skin is calibrated before the clock: a chunk is predicted at step 0, then every
    # `execute` steps
    frames = execute * np.arange(len(z))
    events = meta["episodes"][episode].get("events", [])
    presses = [(t0, name) for t0, name in events if name in ("press", "release")]
    touched = np.zeros(len(z), bool)
    if presses:
        for t0, name in presses:
            touched[frames / fps >= t0] = name == "press"
        return z, touched
    from univlat.data.lerobot import LeRobotDataset
    from univlat.eval.contact import contact_device
    from univlat.tactile.preprocess import estimate_baseline

    key = f"observation.tactile.{contact_device(meta.get('task'))}"
    raw = LeRobotDataset(data).load_episode(episode, [key])[key].astype(np.float32)
    calibration = inspect.signature(PolicyController).parameters["calibration_steps"].default
    above = raw - estimate_baseline(raw, calibration)
    return z, above[np.minimum(frames, len(raw) - 1)].max(1) >= TOUCH_COUNTS


def separation(z: np.ndarray, touched: np.ndarray) -> float:
    if touched.all() or not touched.any():
        return float("nan")
    mu_t, mu_f = z[touched].mean(0), z[~touched].mean(0)
    within = np.concatenate([np.linalg.norm(z[touched] - mu_t, axis=1),
                             np.linalg.norm(z[~touched] - mu_f, axis=1)]).mean()
    return float(np.linalg.norm(mu_t - mu_f) / max(within, 1e-12))


def main() -> None:
    import torch
    from open_loop_fit import replay_arguments

    from univlat.model.predictive import collapse_monitors

    args = replay_arguments(__doc__.split("\n")[0]).parse_args()
    parts = [tokens_and_touch(args.checkpoint, args.dataset, e, args.execute)
             for e in range(args.episodes)]
    z = np.concatenate([p[0] for p in parts])
    touched = np.concatenate([p[1] for p in parts])
    mons = {k.split("/")[-1]: float(v) for k, v in
            collapse_monitors(torch.from_numpy(z), "tokens").items()}
    print(f"{args.checkpoint}: {len(z)} chunks, {int(touched.sum())} touched; "
          f"off-diagonal cosine {mons['offdiag_cos']:.3f}, std {mons['std']:.3f}, "
          f"touch separation {separation(z, touched):.2f}")


if __name__ == "__main__":
    main()
