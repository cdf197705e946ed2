"""Normalisation statistics for state, action and tactile, saved with every checkpoint."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from univlat.data.episodes import Episode
from univlat.streaming_stats import RunningStats

# quantile: GR00T's q01/q99 + clip; quantile_unclipped: pi0.5's (LeRobot's QUANTILES), no clip
MODES = ("min_max", "mean_std", "identity", "quantile", "quantile_unclipped")
_QUANTILE_EPS = 1e-8  # LeRobot's denominator where q99 == q01
DEFAULT_MODES = {"state": "min_max", "action": "min_max", "tactile": "identity"}
_EPS = 1e-6  # ranges below this count as constant channels


def compute_stats(x: np.ndarray) -> dict[str, list[float]]:
    """Per-channel min/max/mean/std/q01/q99/count of (N, D) data, as LeRobot's stats.json does."""
    x = np.asarray(x, dtype=np.float64)
    return {
        "min": x.min(0).tolist(), "max": x.max(0).tolist(), "mean": x.mean(0).tolist(),
        "std": x.std(0).tolist(), "q01": np.quantile(x, 0.01, axis=0).tolist(),
        "q99": np.quantile(x, 0.99, axis=0).tolist(), "count": [int(x.shape[0])],
    }


class Normalizer:
    """Maps raw values to the model's space and back; constant channels map to 0 (no blow-up)."""

    def __init__(self, stats: dict[str, dict[str, list[float]]],
                 modes: dict[str, str] | None = None, extras: dict | None = None) -> None:
        self.stats = stats
        self.extras = dict(extras or {})  # e.g. the tactile preprocessor's settings and scales
        self.modes = dict(DEFAULT_MODES if modes is None else modes)
        for key, mode in self.modes.items():
            if mode not in MODES:
                raise ValueError(f"normalisation mode for {key!r}: expected one of {MODES}, "
                                 f"got {mode!r}")
            if mode != "identity" and key not in stats:
                raise KeyError(f"normalisation stats: no entry for {key!r} (mode {mode!r}); "
                               f"have {sorted(stats)}")
        self._arrays = {k: {s: np.asarray(v, dtype=np.float64) for s, v in st.items()}
                        for k, st in stats.items()}
        # every window normalises five arrays: the affine maps are worked out once per key
        self._affines = {k: self._compute_affine(k) for k in set(self.modes) | set(stats)}

    @classmethod
    def fit(cls, episodes: Sequence[Episode], modes: dict[str, str] | None = None) -> Normalizer:
        """Statistics over every frame, read one episode at a time (memory-mapped episodes
        stay on disk): min/max/mean/std exact, q01/q99 to 1/2048 of each channel's range
        (`univlat.streaming_stats`)."""
        stats = {}
        for key in ("state", "action", "tactile"):
            running = RunningStats()
            for e in episodes:
                running.add(getattr(e, key))
            stats[key] = running.result()
        return cls(stats, modes)

    def _affine(self, key: str) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(offset, scale, constant-channel mask) with y = (x - offset) / scale."""
        return self._affines.get(key)  # a key with neither mode nor stats is identity

    def _compute_affine(self, key: str) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        mode = self.modes.get(key, "identity")
        if mode == "identity":
            return None
        a = self._arrays[key]
        if mode in ("min_max", "quantile"):
            lo, hi = (a["q01"], a["q99"]) if mode == "quantile" else (a["min"], a["max"])
            rng = hi - lo
            offset, scale = (hi + lo) / 2, rng / 2
        else:
            rng = a["std"]
            offset, scale = a["mean"], a["std"]
        const = np.isclose(hi, lo) if mode == "quantile" else rng < _EPS  # as GR00T decides
        return offset, np.where(const, 1.0, scale), const

    def _quantile_range(self, key: str) -> tuple[np.ndarray, np.ndarray]:
        a = self._arrays[key]
        d = a["q99"] - a["q01"]
        return a["q01"], np.where(d == 0, _QUANTILE_EPS, d)

    def normalize(self, key: str, x: np.ndarray) -> np.ndarray:
        if self.modes.get(key) == "quantile_unclipped":  # 2 (x - q01) / (q99 - q01) - 1
            lo, d = self._quantile_range(key)
            self._check(key, x, lo)
            return (2.0 * (x - lo) / d - 1.0).astype(x.dtype if x.dtype.kind == "f"
                                                      else np.float32)
        aff = self._affine(key)
        if aff is None:
            return x
        offset, scale, const = aff
        self._check(key, x, offset)
        y = (x - offset) / scale
        if self.modes.get(key) == "quantile":  # GR00T clips what falls outside [q01, q99]
            y = np.clip(y, -1.0, 1.0)
        return np.where(const, 0.0, y).astype(x.dtype if x.dtype.kind == "f" else np.float32)

    def unnormalize(self, key: str, y: np.ndarray) -> np.ndarray:
        if self.modes.get(key) == "quantile_unclipped":
            lo, d = self._quantile_range(key)
            self._check(key, y, lo)
            return ((y + 1.0) * d / 2.0 + lo).astype(y.dtype if y.dtype.kind == "f"
                                                      else np.float32)
        aff = self._affine(key)
        if aff is None:
            return y
        offset, scale, const = aff
        self._check(key, y, offset)
        if self.modes.get(key) == "quantile":
            y = np.clip(y, -1.0, 1.0)
        x = y * scale + offset
        return np.where(const, offset, x).astype(y.dtype if y.dtype.kind == "f" else np.float32)

    @staticmethod
    def _check(key: str, x: np.ndarray, ref: np.ndarray) -> None:
        if x.shape[-1] != ref.shape[-1]:
            raise ValueError(f"normalise {key!r}: expected last dimension {ref.shape[-1]}, "
                             f"got shape {x.shape}")

    def to_dict(self) -> dict:
        return {"modes": self.modes, "stats": self.stats, "extras": self.extras}

    @classmethod
    def from_dict(cls, data: dict) -> Normalizer:
        for key in ("modes", "stats"):
            if key not in data:
                raise KeyError(f"normalisation file: missing key {key!r}")
        return cls(data["stats"], data["modes"], data.get("extras"))

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict()))

    @classmethod
    def load(cls, path: str | Path) -> Normalizer:
        return cls.from_dict(json.loads(Path(path).read_text()))
