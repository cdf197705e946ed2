"""Raw skin counts -> encoder features: baseline, deadband, region gather, sleeve pooling, scale.

One implementation for numpy (datasets, statistics) and torch (the deployment loop): every
function takes either and returns the same type, with the same numbers.

    raw (..., C) per device --baseline--> max(raw - b, 0) --deadband--> 0 below `deadband`
      --gather--> region grids --sleeve pooling (mean over circumference)--> / region scale
      --concat--> (..., F) in layout region order
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Union

import numpy as np
import torch

from univlat.streaming_stats import StreamingQuantiles
from univlat.tactile.layout import SkinLayout

Array = Union[np.ndarray, torch.Tensor]  # noqa: UP007 - readable in signatures
_EPS = 1e-6


def _is_torch(x: Array) -> bool:
    return isinstance(x, torch.Tensor)


def _float(x: Array) -> Array:
    return x.float() if _is_torch(x) else np.asarray(x, dtype=np.float32)


def _take(x: Array, idx: np.ndarray) -> Array:
    return x[..., torch.as_tensor(idx, device=x.device)] if _is_torch(x) else x[..., idx]


def _like(x: Array, v: Array) -> Array:
    if _is_torch(v):  # a per-sample baseline given as a tensor stays on its device
        return v.to(x.device, x.dtype) if _is_torch(x) else v.cpu().numpy().astype(x.dtype)
    v = np.asarray(v, dtype=np.float32)
    return torch.as_tensor(v, dtype=x.dtype, device=x.device) if _is_torch(x) else v.astype(x.dtype)


def correct(raw: Array, baseline: Array | np.ndarray | None, deadband: float) -> Array:
    """max(raw - baseline, 0), then values below `deadband` counts set to 0 (sensor noise)."""
    x = _float(raw)
    if baseline is not None:
        x = x - _like(x, baseline)
    if _is_torch(x):
        x = torch.clamp(x, min=0.0)
        return torch.where(x < deadband, torch.zeros_like(x), x)
    x = np.maximum(x, 0.0)
    return np.where(x < deadband, np.float32(0.0), x).astype(np.float32)


def pool_sleeve(grid: Array) -> Array:
    """(..., axial, circumferential) -> (..., axial): mean around the arm, rotation-invariant."""
    return grid.mean(dim=-1) if _is_torch(grid) else grid.mean(axis=-1, dtype=np.float32)


def estimate_baseline(raw: np.ndarray, frames: int = 10) -> np.ndarray:
    """Per-channel baseline from the first `frames` frames of an episode: (T, C) -> (C,)."""
    raw = np.asarray(raw, dtype=np.float32)
    if raw.ndim != 2 or len(raw) == 0:
        raise ValueError(f"baseline: expected raw frames (T, C) with T > 0, got {raw.shape}")
    return raw[:frames].mean(axis=0)


@dataclass
class TactilePreprocessor:
    """The one tactile path shared by training data and the robot-side loop."""

    layout: SkinLayout
    deadband: float = 2.0  # counts after baseline removal
    baseline: dict[str, np.ndarray] = field(default_factory=dict)  # device -> (C,), optional
    region_scale: np.ndarray | None = None  # (R,) from dataset statistics, optional

    def __post_init__(self) -> None:
        self._idx = [np.asarray(r.channels, dtype=np.int64) for r in self.layout.regions]
        if self.region_scale is not None:
            scale = np.asarray(self.region_scale, dtype=np.float32)
            if scale.shape != (len(self.layout.regions),):
                raise ValueError(f"region_scale: expected shape ({len(self.layout.regions)},), "
                                 f"got {scale.shape}")
            self.region_scale = np.where(scale < _EPS, 1.0, scale).astype(np.float32)

    @property
    def feature_dim(self) -> int:
        return sum(self.layout.feature_dims)

    def check(self, frames: dict[str, Array]) -> None:
        for d in self.layout.devices:
            if d.name not in frames:
                raise KeyError(f"tactile frames: missing device {d.name!r}; got {sorted(frames)}")
            if frames[d.name].shape[-1] != d.channels:
                raise ValueError(f"tactile device {d.name!r}: expected {d.channels} channels, "
                                 f"got shape {tuple(frames[d.name].shape)}")

    def region_grids(self, frames: dict[str, Array],
                     baseline: dict[str, np.ndarray] | None = None) -> list[Array]:
        """Corrected counts per region, (..., rows, cols) each, in layout order."""
        self.check(frames)
        base = self.baseline if baseline is None else baseline
        corrected = {d: correct(frames[d], base.get(d), self.deadband)
                     for d in self.layout.device_names}
        return [_take(corrected[r.device], idx).reshape(*corrected[r.device].shape[:-1], *r.grid)
                for r, idx in zip(self.layout.regions, self._idx, strict=True)]

    def unscaled_features(self, frames: dict[str, Array],
                          baseline: dict[str, np.ndarray] | None = None) -> list[Array]:
        out = []
        for r, g in zip(self.layout.regions, self.region_grids(frames, baseline), strict=True):
            out.append(pool_sleeve(g) if r.kind == "sleeve" else g.reshape(*g.shape[:-2], -1))
        return out

    def __call__(self, frames: dict[str, Array],
                 baseline: dict[str, np.ndarray] | None = None) -> Array:
        """Device frames {name: (..., C)} -> features (..., F), F = sum(layout.feature_dims)."""
        parts = self.unscaled_features(frames, baseline)
        if self.region_scale is not None:
            parts = [p / float(s) for p, s in zip(parts, self.region_scale, strict=True)]
        return torch.cat(parts, dim=-1) if _is_torch(parts[0]) else np.concatenate(parts, -1)

    # -- statistics ------------------------------------------------------------------------------
    def fit_region_scale(self, episodes: list[dict[str, np.ndarray]], quantile: float = 0.99,
                         baselines: list[dict[str, np.ndarray]] | None = None) -> np.ndarray:
        """Per-region normalisation from a dataset: the `quantile` of a region's non-zero
        features (a region that never saw contact keeps scale 1, not a division by ~0)."""
        fit = RegionScaleFit(len(self.layout.regions), quantile)
        for i, frames in enumerate(episodes):
            fit.add(self.unscaled_features(frames, baselines[i] if baselines else None))
        self.region_scale = fit.result()
        return self.region_scale

    def to_dict(self) -> dict:
        return {"layout": self.layout.to_dict(), "deadband": self.deadband,
                "baseline": {k: np.asarray(v).tolist() for k, v in self.baseline.items()},
                "region_scale": None if self.region_scale is None else self.region_scale.tolist()}

    @classmethod
    def from_dict(cls, data: dict) -> TactilePreprocessor:
        scale = data.get("region_scale")
        return cls(SkinLayout.from_dict(data["layout"]), float(data["deadband"]),
                   {k: np.asarray(v, np.float32) for k, v in data.get("baseline", {}).items()},
                   None if scale is None else np.asarray(scale, np.float32))


class RegionScaleFit:
    """`fit_region_scale` over episodes given one at a time: a histogram per region of its
    non-zero features (`StreamingQuantiles`, 65536 bins: the scale to within 1/16384 of the
    region's largest feature), so a dataset's skin is never held whole."""

    def __init__(self, regions: int, quantile: float = 0.99, bins: int = 65536) -> None:
        self.quantile = quantile
        self._per_region = [StreamingQuantiles(1, bins) for _ in range(regions)]

    def add(self, parts: list[np.ndarray]) -> None:
        """One episode's `unscaled_features`, a (..., D_r) array per region."""
        for hist, part in zip(self._per_region, parts, strict=True):
            values = np.asarray(part).ravel()
            values = values[values > 0]
            if values.size:
                hist.add(values[:, None])

    def result(self) -> np.ndarray:
        scale = [float(h.quantile(self.quantile)[0]) if h.count else 1.0
                 for h in self._per_region]
        return np.where(np.asarray(scale) < _EPS, 1.0, scale).astype(np.float32)


def load_calibration(path: str | Path, layout: SkinLayout) -> dict[str, np.ndarray]:
    """A calibration file: {"baseline": {device: [C counts]}} recorded with no contact."""
    data = json.loads(Path(path).read_text())
    if "baseline" not in data:
        raise KeyError(f"{path}: calibration file needs a 'baseline' object")
    out = {}
    for name, values in data["baseline"].items():
        expected = layout.device(name).channels
        arr = np.asarray(values, dtype=np.float32)
        if arr.shape != (expected,):
            raise ValueError(f"{path}: baseline of {name!r} expected {expected} values, got "
                             f"shape {arr.shape}")
        out[name] = arr
    return out


def latest_sample_index(sample_times: np.ndarray, grid_times: np.ndarray,
                        tolerance: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """For each grid time, the index of the latest sensor sample at or before it.

    Returns (index, valid): `valid` is False where no sample precedes the grid time (the index
    is then clamped to 0). Resamples the 100 Hz skin stream onto the 50 Hz observation grid.
    """
    s = np.asarray(sample_times, dtype=np.float64)
    g = np.asarray(grid_times, dtype=np.float64)
    if s.ndim != 1 or len(s) == 0:
        raise ValueError(f"sample timestamps: expected a non-empty 1-D array, got shape {s.shape}")
    if np.any(np.diff(s) < 0):
        bad = int(np.argmax(np.diff(s) < 0))
        raise ValueError(f"sample timestamps are not sorted: t[{bad}]={s[bad]} > "
                         f"t[{bad + 1}]={s[bad + 1]}")
    idx = np.searchsorted(s, g + tolerance, side="right") - 1
    valid = idx >= 0
    return np.clip(idx, 0, len(s) - 1), valid
