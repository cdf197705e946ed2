"""Encode every frame once with the frozen image encoder, so training never re-encodes the
current view or the four future views of each window."""

from __future__ import annotations

import logging
from collections.abc import Sequence

import numpy as np
import torch
from tqdm.auto import tqdm

from univlat.data.episodes import Episode
from univlat.model.backbone import VisionLanguageBackbone

log = logging.getLogger(__name__)


@torch.no_grad()
def cache_visual_features(episodes: Sequence[Episode], backbone: VisionLanguageBackbone,
                          batch_frames: int = 32, keep_images: bool = False,
                          progress: bool = True) -> None:
    """Fill `image_features` (T, V, P, D) float16 and `visual_latent` (T, D) in place."""
    todo = [e for e in episodes if e.image_features is None and e.images is not None]
    total = sum(len(e) for e in todo)
    bar = tqdm(total=total, desc="encoding frames", unit="frame", disable=not progress)
    for ep in todo:
        chunks = []
        for lo in range(0, len(ep), batch_frames):
            imgs = torch.from_numpy(ep.images[lo : lo + batch_frames]).permute(0, 1, 4, 2, 3)
            chunks.append(backbone.encode_images(imgs).half().cpu().numpy())
            bar.update(len(imgs))
        ep.image_features = np.concatenate(chunks)
        mask = torch.ones(ep.image_features.shape[:2], dtype=torch.bool)
        ep.visual_latent = backbone.visual_latent(
            torch.from_numpy(ep.image_features), mask).numpy().astype(np.float32)
        if not keep_images:
            ep.images = None
    bar.close()
