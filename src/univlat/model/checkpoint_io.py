"""Checkpoint files of a policy: config.json + model.safetensors + normalization.json.

The model-level half of checkpoints (what deployment and evaluation read); the training state
beside it (optimiser, scheduler, RNG, step) belongs to `univlat.train.checkpoint`. Every
checkpoint directory is written under a temporary name and renamed into place, so a crash
leaves either the old checkpoint or the new one, never half of one.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from univlat.config import PolicyConfig
from univlat.data.normalize import Normalizer
from univlat.model.policy import AUX_PREFIX, Policy, build_policy

CONFIG, WEIGHTS, NORMALIZATION = "config.json", "model.safetensors", "normalization.json"
LATEST = "latest"


class CheckpointError(RuntimeError):
    pass


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomically(final: Path, fill) -> Path:
    """Call `fill(tmp_dir)` then rename tmp_dir to `final` (replacing an older one)."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.parent / f".tmp-{final.name}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    fill(tmp)
    for f in tmp.rglob("*"):
        if f.is_file():
            with open(f, "rb+") as fh:
                os.fsync(fh.fileno())
    if final.exists():
        trash = final.parent / f".old-{final.name}-{os.getpid()}"
        os.replace(final, trash)
        os.replace(tmp, final)
        shutil.rmtree(trash)
    else:
        os.replace(tmp, final)
    _fsync_dir(final.parent)
    return final


def release_kind(path: str | Path) -> str | None:
    """'gr00t' for a GR00T N1.7 directory, 'pi05' for a pi0.5 one (LeRobot's or openpi's
    layout), released or a univlat fine-tune of one; None for univlat's own format."""
    f = Path(path) / CONFIG
    if not f.is_file():
        return None
    try:
        cfg = json.loads(f.read_text())
    except json.JSONDecodeError:
        return None
    if not isinstance(cfg, dict):
        return None
    if cfg.get("model_type") == "Gr00tN1d7":
        return "gr00t"
    if cfg.get("type") == "pi05" or {"action_expert_variant", "action_horizon"} <= set(cfg):
        return "pi05"
    return None


def is_gr00t_dir(path: str | Path) -> bool:
    """A GR00T N1.7 checkpoint directory (released, or a univlat fine-tune of one)?"""
    return release_kind(path) == "gr00t"


def save_model_files(directory: Path, model: Policy, normalizer: Normalizer | None,
                     inference_only: bool = False) -> None:
    """A policy built on a GR00T N1.7 checkpoint is saved in that released layout (plus our
    normalization.json); every other policy as config.json + model.safetensors."""
    if getattr(model, "gr00t", None) is not None:
        from univlat.model.gr00t.checkpoint import save_gr00t

        save_gr00t(directory, model, normalizer, inference_only)
        if normalizer is not None:
            normalizer.save(directory / NORMALIZATION)
        return
    if getattr(model, "pi05_assets", None) is not None:
        from univlat.model.pi05.checkpoint import save_pi05

        save_pi05(directory, model, normalizer, inference_only)
        return
    model.cfg.save(directory / CONFIG)
    state = {k: v.detach().cpu().contiguous()
             for k, v in model.checkpoint_state_dict(inference_only).items()}
    meta = {"format": "univlat", "inference_only": str(inference_only).lower()}
    save_file(state, str(directory / WEIGHTS), metadata=meta)
    if normalizer is not None:
        normalizer.save(directory / NORMALIZATION)


def load_policy(path: str | Path, inference_only: bool = True,
                device: str | torch.device = "cpu") -> tuple[Policy, Normalizer | None]:
    """Rebuild a policy from a checkpoint or export directory.

    With `inference_only` the predictors and EMA teachers are never built, and their weights
    (if the checkpoint has them) are skipped.
    """
    path = Path(path)
    if release_kind(path) == "pi05":
        from univlat.model.pi05.checkpoint import load_pi05

        model, _, assets = load_pi05(path, inference_only=inference_only, device=device)
        return model.eval(), assets.normalizer
    if is_gr00t_dir(path):
        from univlat.model.gr00t.checkpoint import load_gr00t

        model, _, assets = load_gr00t(path, inference_only=inference_only, device=device)
        normalizer = (Normalizer.load(path / NORMALIZATION) if (path / NORMALIZATION).is_file()
                      else assets.normalizer())
        return model.eval(), normalizer
    for name in (CONFIG, WEIGHTS):
        if not (path / name).is_file():
            raise CheckpointError(f"{path}: missing {name}; is this a univlat checkpoint?")
    cfg = PolicyConfig.load(path / CONFIG)
    model = build_policy(cfg, inference_only=inference_only)
    try:
        state = load_file(str(path / WEIGHTS))
    except Exception as err:  # safetensors raises its own error types for corrupt files
        raise CheckpointError(f"{path / WEIGHTS}: cannot read ({err})") from err
    if inference_only:
        state = {k: v for k, v in state.items() if not k.startswith(AUX_PREFIX)}
    load_state(model, state, str(path / WEIGHTS))
    normalizer = Normalizer.load(path / NORMALIZATION) if (path / NORMALIZATION).is_file() else None
    return model.to(device).eval(), normalizer


def read_weights(path: str | Path) -> dict[str, torch.Tensor]:
    """All tensors of a checkpoint directory, single file or shards with their index."""
    path = Path(path)
    index = path / "model.safetensors.index.json"
    files = ([path / f for f in sorted(set(json.loads(index.read_text())["weight_map"].values()))]
             if index.is_file() else [path / WEIGHTS])
    state: dict[str, torch.Tensor] = {}
    for f in files:
        try:
            state.update(load_file(str(f)))
        except Exception as err:  # safetensors raises its own error types for corrupt files
            raise CheckpointError(f"{f}: cannot read ({err})") from err
    return state


def read_policy_weights(model: Policy, path: str | Path) -> dict[str, torch.Tensor]:
    """A checkpoint's tensors under `model`'s own names (a pi0.5 directory renames them)."""
    if getattr(model, "pi05_assets", None) is not None:
        from univlat.model.pi05.checkpoint import read_own_weights

        return read_own_weights(path, model)
    return read_weights(path)


def load_state(model: Policy, state: dict[str, torch.Tensor], source: str) -> None:
    tied = set(getattr(model.backbone, "tied_keys", ())) if hasattr(model, "backbone") else set()
    expected = {k: v for k, v in model.checkpoint_state_dict().items()
                if k.removeprefix("backbone.") not in tied}
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    if missing or unexpected:
        more = "..." if len(missing) > 8 else ""
        raise CheckpointError(f"{source}: missing keys {missing[:8]}{more}, "
                              f"unexpected keys {unexpected[:8]}")
    for k, v in state.items():
        if v.shape != expected[k].shape:
            raise CheckpointError(f"{source}: {k} has shape {tuple(v.shape)}, the model expects "
                                  f"{tuple(expected[k].shape)}")
    model.load_state_dict(state, strict=False)


def export_policy(checkpoint: str | Path, out: str | Path) -> Path:
    """A deployment copy: no predictors, no EMA teachers, no optimiser state."""
    model, normalizer = load_policy(checkpoint, inference_only=True)
    return write_atomically(Path(out), lambda d: save_model_files(d, model, normalizer, True))


def has_weights(path: Path) -> bool:
    return (path / WEIGHTS).is_file() or (path / "model.safetensors.index.json").is_file()


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    run_dir = Path(run_dir)
    pointer = run_dir / LATEST
    if pointer.is_file():
        cand = run_dir / pointer.read_text().strip()
        if has_weights(cand):
            return cand
    cands = sorted(p for p in run_dir.glob("checkpoint-*") if has_weights(p))
    return cands[-1] if cands else None


def write_latest_pointer(run_dir: Path, name: str) -> None:
    tmp = run_dir / f".{LATEST}.tmp"
    tmp.write_text(name + "\n")
    os.replace(tmp, run_dir / LATEST)
