from __future__ import annotations

import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; before anything imports mujoco
if os.environ.get("PYTEST_XDIST_WORKER"):
    # under pytest-xdist the workers already fill the cores: one thread each, set before torch
    # loads so that every thread (a server's too) gets it, not only the one that calls
    # torch.set_num_threads (a served inference must equal the direct one bit for bit)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("MKL_NUM_THREADS", "1")

import pytest
import torch

from univlat.config import PolicyConfig, backbone_kind_for, make_config
from univlat.model.policy import UniVLaTPolicy

torch.set_num_threads(1 if os.environ.get("PYTEST_XDIST_WORKER") else 2)


def tiny_config(variant: str = "univlat", **overrides) -> PolicyConfig:
    """The tiny preset on the toy backbone (a variant with its own encoder keeps it), shrunk
    further so tests run in milliseconds."""
    base = {"backbone.kind": backbone_kind_for(variant, "toy"), "head.dropout": 0.0}
    base.update(overrides)
    return make_config("tiny", variant, **base)


def make_batch(cfg: PolicyConfig, B: int = 3, seed: int = 0, views: int = 2,
               images_future: bool = False) -> dict:
    g = torch.Generator().manual_seed(seed)
    K, T, F = cfg.prediction.horizon, cfg.tactile.history, cfg.tactile.feature_dim
    H, Da, Ds = cfg.head.action_horizon, cfg.action_dim, cfg.state_dim
    batch = {
        "instruction": ["walk forward when touched on the back"] * B,
        "images": torch.rand(B, views, 3, 32, 32, generator=g),
        "image_mask": torch.ones(B, views, dtype=torch.bool),
        "state": torch.randn(B, Ds, generator=g),
        "tactile": torch.rand(B, T, F, generator=g),
        "tactile_history_is_pad": torch.zeros(B, T, dtype=torch.bool),
        "action": torch.rand(B, H, Da, generator=g) * 2 - 1,
        "action_is_pad": torch.zeros(B, H, dtype=torch.bool),
        "tactile_future": torch.rand(B, K, F, generator=g),
        "state_future": torch.randn(B, K, Ds, generator=g),
        "future_is_pad": torch.zeros(B, K, dtype=torch.bool),
    }
    if images_future:
        batch["images_future"] = torch.rand(B, K, views, 3, 32, 32, generator=g)
    else:
        batch["visual_future_latent"] = torch.randn(B, K, cfg.backbone.toy_image_dim, generator=g)
    return batch


def seeded_loss(model: UniVLaTPolicy, batch: dict, key: str = "loss", seed: int = 1) -> float:
    torch.manual_seed(seed)
    return float(model(batch)[key].detach())


@pytest.fixture
def policy() -> UniVLaTPolicy:
    torch.manual_seed(0)
    return UniVLaTPolicy(tiny_config())


def write_tiny_checkpoint(path, variant: str = "univlat", with_skin_path: bool = True):
    """A tiny toy-backbone checkpoint with the JQ skin preprocessing, as a server loads it."""
    from univlat.serve.smoke import write_untrained_checkpoint

    return write_untrained_checkpoint(path, variant, with_skin_path=with_skin_path)


# The LeRobot environment that tests marked `lerobot` run LeRobot's own code in
LEROBOT_PYTHON = Path(os.environ.get("LEROBOT_PYTHON",
                                     Path.home() / ".cache/lerobot-ref-venv/bin/python"))
LEROBOT_MARKS = [
    pytest.mark.lerobot,
    pytest.mark.skipif(not LEROBOT_PYTHON.is_file(),
                       reason=f"no LeRobot environment at {LEROBOT_PYTHON} (LEROBOT_PYTHON)"),
]
