"""Encode every frame once with the frozen image encoder, so training never re-encodes the
current view or the four future views of each window.

With a cache directory, the features of each episode are stored on disk under a key made of
the encoder, the view transform and the episode's source (dataset, index, file stamp), and
reused by every later run on the same (backbone, dataset).

A trainable image encoder (`needs_raw_frames`, the from-scratch baseline's) has nothing to
cache: its episodes keep their uint8 frames instead, passed once through the same deployment
view transform, so training sees what `ChunkPredictor` will feed it.
"""

from __future__ import annotations

import hashlib
import logging
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from univlat.data.cache_files import remove_stale_temporaries, temporary_path
from univlat.data.episodes import Episode
from univlat.data.image_transforms import ViewTransform
from univlat.data.streaming import TransformedFrames, transform_views
from univlat.model.backbone import VisionLanguageBackbone
from univlat.model.scratch_encoder import ScratchImageEncoder

log = logging.getLogger(__name__)


def default_cache_dir() -> Path:
    return Path(os.environ.get("UNIVLAT_CACHE", Path.home() / ".cache" / "univlat")) / "visual"


# bumped when what a transform computes changes under the same settings (2: uint8 resizes)
CACHE_VERSION = 2


def _key(ep: Episode, backbone: VisionLanguageBackbone, transform: ViewTransform | None) -> str:
    text = f"v{CACHE_VERSION}|{backbone.cache_identity()}|{transform}|{ep.source}"
    return hashlib.sha256(text.encode()).hexdigest()[:32]


@torch.no_grad()
def _encode(images: np.ndarray, backbone: VisionLanguageBackbone,
            transform: ViewTransform | None, batch_frames: int, bar) -> np.ndarray:
    chunks = []
    for lo in range(0, len(images), batch_frames):
        imgs = torch.from_numpy(images[lo : lo + batch_frames]).permute(0, 1, 4, 2, 3)
        if transform is not None:
            imgs = transform(imgs)
        chunks.append(backbone.encode_images(imgs).half().cpu().numpy())
        bar.update(len(imgs))
    return np.concatenate(chunks)


def keep_raw_frames(episodes: Sequence[Episode], transform: ViewTransform | None,
                    batch_frames: int = 256, hold: bool = True) -> None:
    """For a trainable encoder: keep `images` (T, V, H, W, 3) uint8, in the deployment view
    transform when one is given (uint8 in, uint8 out, a few hundred frames at a time).

    `hold=False`: episodes whose source decodes segments keep no frames; their source is
    wrapped in the transform and windows stream them (`univlat.data.streaming`)."""
    streamed = 0
    for ep in episodes:
        if not hold and ep.images is None and hasattr(ep.frame_source, "segment"):
            if transform is not None:
                ep.frame_source = TransformedFrames(ep.frame_source, transform, batch_frames)
            streamed += 1
            continue
        ep.images = ep.frames()
        if ep.images is None:
            raise ValueError(f"episode {ep.task!r} ({ep.source or 'no source'}): no frames; a "
                             "trainable image encoder needs the raw views")
        if transform is not None:
            ep.images = transform_views(ep.images, transform, batch_frames)
    if streamed:
        log.info("%d episodes stream their frames to an encoder that reads them", streamed)
    held = [e for e in episodes if e.images is not None]
    if held:
        log.info("%d episodes keep their frames for an encoder that reads them (%.0f MiB "
                 "uint8)", len(held), sum(e.images.nbytes for e in held) / 2**20)


def cache_visual_features(episodes: Sequence[Episode],
                          backbone: VisionLanguageBackbone | ScratchImageEncoder,
                          batch_frames: int = 32, keep_images: bool = False,
                          progress: bool = True, transform: ViewTransform | None = None,
                          cache_dir: str | Path | None = None, hold_frames: bool = True) -> None:
    """Fill `image_features` (T, V, P, D) float16 and `visual_latent` (T, D) in place.

    `transform` is the deployment (centre-crop) view transform; `cache_dir` enables the on-disk
    cache for episodes that know their `source`. For a backbone that `needs_raw_frames` this
    is `keep_raw_frames` instead (no features, no cache; `hold_frames=False` streams them).
    """
    if getattr(backbone, "needs_raw_frames", False):
        keep_raw_frames(episodes, transform, hold=hold_frames)
        if hasattr(backbone, "encode_visual_latents"):  # a frozen VLM fed raw frames
            _cache_frame_latents(episodes, backbone, cache_dir, progress)
        return
    todo = [e for e in episodes if e.image_features is None and e.num_views is not None]
    bar = tqdm(total=sum(len(e) for e in todo), desc="encoding frames", unit="frame",
               disable=not progress)
    hits = 0
    if cache_dir is not None:
        remove_stale_temporaries(Path(cache_dir))
    for ep in todo:
        path = None
        if cache_dir is not None and ep.source:
            path = Path(cache_dir) / f"{_key(ep, backbone, transform)}.npy"
        feats = _read_cached(path, (len(ep), ep.num_views))  # a hit decodes no video
        if feats is not None:
            hits += 1
            bar.update(len(ep))
        else:
            frames = ep.frames()
            feats = _encode(frames, backbone, transform, batch_frames, bar)
            _write_cached(path, feats)
            feats = _read_cached(path, feats.shape[:2]) if path is not None else feats
            if keep_images:
                ep.images = frames
        ep.image_features = feats  # (T, V, P, D) float16, memory-mapped from the cache
        mask = torch.ones(feats.shape[:2], dtype=torch.bool)
        ep.visual_latent = backbone.visual_latent(
            torch.from_numpy(np.array(feats)), mask).numpy().astype(np.float32)
        if keep_images and ep.images is None:
            ep.images = ep.frames()
        if not keep_images:
            ep.images = None
    bar.close()
    if cache_dir is not None:
        log.info("visual cache %s: %d of %d episodes reused", cache_dir, hits, len(todo))


def _cache_frame_latents(episodes: Sequence[Episode], backbone, cache_dir: str | Path | None,
                         progress: bool, batch_frames: int = 32) -> None:
    """`visual_latent` (T, D) per episode from a frozen VLM's vision tower (GR00T's), which
    reads raw frames itself: the frames stay, the future-frame targets are computed once."""
    todo = [e for e in episodes if e.visual_latent is None]
    bar = tqdm(total=sum(len(e) for e in todo), desc="visual targets", unit="frame",
               disable=not progress)
    for ep in todo:
        path = None
        if cache_dir is not None and ep.source:
            path = Path(cache_dir) / f"{_key(ep, backbone, None)}.latent.npy"
        lat = _read_cached(path, (len(ep),))
        if lat is not None:
            ep.visual_latent = lat
            bar.update(len(ep))
            continue
        parts = []
        frames = ep.frames()
        for lo in range(0, len(ep), batch_frames):
            parts.append(backbone.encode_visual_latents(frames[lo:lo + batch_frames]).numpy())
            bar.update(min(batch_frames, len(ep) - lo))
        ep.visual_latent = np.concatenate(parts).astype(np.float32)
        _write_cached(path, ep.visual_latent)
    bar.close()


def _read_cached(path: Path | None, leading: tuple[int, ...]) -> np.ndarray | None:
    """A cached array whose leading dimensions match the episode (else it is stale), memory-
    mapped: windows read the frames they need, so the features of a dataset need not fit in
    memory."""
    if path is None or not path.is_file():
        return None
    arr = np.asarray(np.load(path, mmap_mode="r"))  # a plain view: no np.memmap overhead
    return arr if arr.shape[:len(leading)] == tuple(leading) else None


def _write_cached(path: Path | None, arr: np.ndarray) -> None:
    """Written under a temporary name and renamed, so a reader never sees half a file."""
    if path is None:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_path(path)
    np.save(tmp, arr)
    os.replace(tmp, path)
