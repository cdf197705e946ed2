"""In-memory episodes: the one source format every loader (synthetic, LeRobot) produces."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np


@dataclass
class Episode:
    """One demonstration on the 50 Hz observation grid (T frames)."""

    instruction: str
    state: np.ndarray  # (T, Ds) float32 proprio
    action: np.ndarray  # (T, Da) float32 motion tokens
    tactile: np.ndarray  # (T, F) float32 preprocessed region features
    images: np.ndarray | None = None  # (T, V, H, W, 3) uint8
    image_features: np.ndarray | None = None  # (T, V, P, D) frozen-encoder cache (float16)
    visual_latent: np.ndarray | None = None  # (T, Dv) frozen visual latent cache
    extras: dict[str, np.ndarray] = field(default_factory=dict)  # per-frame labels, events
    task: str = ""
    source: str = ""  # where it came from (dataset + episode + file stamp): keys on-disk caches
    # decodes `images` on demand (a picklable handle with a `views` count), so a loader need
    # not hold every episode's frames: the feature cache reads them one episode at a time
    frame_source: Callable[[], np.ndarray] | None = None

    def frames(self) -> np.ndarray | None:
        """(T, V, H, W, 3) uint8: the frames held, else decoded from `frame_source`."""
        if self.images is not None:
            return self.images
        return None if self.frame_source is None else self.frame_source()

    @property
    def num_views(self) -> int | None:
        if self.images is not None:
            return int(self.images.shape[1])
        return getattr(self.frame_source, "views", None)

    def __post_init__(self) -> None:
        T = len(self.state)
        for name in ("action", "tactile", "images", "image_features", "visual_latent"):
            value = getattr(self, name)
            if value is not None and len(value) != T:
                raise ValueError(f"episode {self.task!r}: {name} has {len(value)} frames, "
                                 f"state has {T}; every per-frame array must match")
        for name, arr, ndim in (("state", self.state, 2), ("action", self.action, 2),
                                ("tactile", self.tactile, 2)):
            if arr.ndim != ndim:
                raise ValueError(f"episode {self.task!r}: {name} expected {ndim} dims "
                                 f"(T, D), got shape {arr.shape}")
        if self.images is not None and (self.images.ndim != 5 or self.images.shape[-1] != 3):
            raise ValueError(f"episode {self.task!r}: images expected (T, V, H, W, 3), got "
                             f"{self.images.shape}")

    def __len__(self) -> int:
        return len(self.state)
