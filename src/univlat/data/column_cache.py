"""Each episode's per-frame numbers (state, action, preprocessed skin) in one float32 file,
memory-mapped: training reads the rows a window needs, so a dataset's columns need not fit in
memory, and a later run on the same data and skin settings opens them without reading a
parquet file.

    <dir>/<key>.npy          (T, Ds + Da + F) float32, [state | action | tactile]
    <dir>/read-<key>.json    a read of a set of episodes: its region scale and warnings

A key hashes the episode's source (dataset, episode, data-file stamp) with the skin settings
and the region scale, so a changed file, layout, deadband, baseline or scale is a miss. Files
are written under a temporary name and renamed: a reader never sees half of one.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np

from univlat.data.cache_files import remove_stale_temporaries, temporary_path

COLUMNS_VERSION = 1


def _hash(*parts: str) -> str:
    return hashlib.sha256("|".join((f"v{COLUMNS_VERSION}", *parts)).encode()).hexdigest()[:32]


def scale_text(scale: np.ndarray | None) -> str:
    return "none" if scale is None else np.asarray(scale, np.float32).tobytes().hex()


class ColumnCache:
    """Where the episodes of one (settings) read land; None `root`: held in memory instead."""

    def __init__(self, root: str | Path | None, settings: str) -> None:
        self.root = None if root is None else Path(root)
        self.settings = settings
        if self.root is not None:
            remove_stale_temporaries(self.root)

    def path(self, source: str, scale: np.ndarray | None) -> Path | None:
        if self.root is None or not source:
            return None
        return self.root / f"{_hash(self.settings, source, scale_text(scale))}.npy"

    def read(self, source: str, scale: np.ndarray | None, frames: int) -> np.ndarray | None:
        path = self.path(source, scale)
        if path is None or not path.is_file():
            return None
        arr = np.asarray(np.load(path, mmap_mode="r"))  # a plain view of the mapping
        return arr if len(arr) == frames else None

    def sink(self, source: str, shape: tuple[int, int]) -> np.ndarray:
        """Rows to fill for one episode: a file mapped for writing (under a temporary name),
        or memory."""
        path = self.path(source, None)
        if path is None:
            return np.empty(shape, np.float32)
        path.parent.mkdir(parents=True, exist_ok=True)
        return np.lib.format.open_memmap(self._tmp(path), mode="w+", dtype=np.float32,
                                         shape=shape)

    def park(self, source: str, rows: np.ndarray) -> np.ndarray | Path:
        """Filled rows set aside until the scale is known: a file is flushed and unmapped
        (its pages leave this process), memory is kept as it is."""
        path = self.path(source, None)
        if path is None:
            return rows
        rows.flush()
        del rows
        return self._tmp(path)

    def commit(self, source: str, parked: np.ndarray | Path, first: int,
               per_feature: np.ndarray | None, scale: np.ndarray | None) -> np.ndarray:
        """Columns `first:` divided by `per_feature`, stored under the final key and read
        back memory-mapped (untouched pages cost no memory), or the rows as they are."""
        if not isinstance(parked, Path):
            if per_feature is not None:
                parked[:, first:] /= per_feature
            return parked
        if per_feature is not None:
            rows = np.lib.format.open_memmap(parked, mode="r+")
            rows[:, first:] /= per_feature
            rows.flush()
            del rows
        final = self.path(source, scale)
        os.replace(parked, final)
        return np.asarray(np.load(final, mmap_mode="r"))

    # -- what a read of a set of episodes found: the region scale, the warnings --------------
    def _meta_path(self, sources: list[str]) -> Path | None:
        if self.root is None or not all(sources):
            return None
        return self.root / f"read-{_hash(self.settings, *sources)}.json"

    def read_meta(self, sources: list[str]) -> dict | None:
        path = self._meta_path(sources)
        return json.loads(path.read_text()) if path is not None and path.is_file() else None

    def write_meta(self, sources: list[str], scale: np.ndarray | None,
                   warnings: list[str]) -> None:
        path = self._meta_path(sources)
        if path is None:
            return
        tmp = self._tmp(path)
        tmp.write_text(json.dumps({"region_scale": None if scale is None
                                   else np.asarray(scale).tolist(), "warnings": warnings}))
        os.replace(tmp, path)

    _tmp = staticmethod(temporary_path)
