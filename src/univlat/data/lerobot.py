"""LeRobot datasets on disk: read v2.1 and v3.0 (pyarrow + PyAV, no lerobot needed).

v3.0 layout (`lerobot_writer` writes it):
    meta/info.json            codebase_version "v3.0", fps, features, totals, path templates,
                              chunks_size and the file size thresholds
    meta/stats.json           min/max/mean/std/count and q01/q10/q50/q90/q99 per feature
    meta/tasks.parquet        task (index) -> task_index
    meta/episodes/chunk-NNN/file-NNN.parquet   length, tasks, index ranges, file indices,
                                               video timestamps, per-episode stats
    meta/modality.json        GR00T's slices of `action` / `observation.state` (when given)
    data/chunk-NNN/file-NNN.parquet            one row per frame, many episodes per file
    videos/<key>/chunk-NNN/file-NNN.mp4        episodes back to back
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from univlat.data.modality import (
    ModalityError,
    Slice,
    modality_slice,
    read_modality,
)
from univlat.data.video import VideoError, decode_video

MOTION_TOKEN_KEY = "action.motion_token"
AUTO_KEYS = ("timestamp", "frame_index", "episode_index", "index", "task_index")
V3_DATA = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
V3_VIDEO = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
V21_DATA = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
V21_VIDEO = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"


class DatasetError(ValueError):
    """A dataset on disk is malformed; the message names the file, episode and key."""


def _pa():
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as err:
        raise ImportError("LeRobot datasets need pyarrow: pip install 'univlat[data]'") from err
    return pa, pq


def _read_table(path: Path):
    _, pq = _pa()
    if not path.is_file():
        raise DatasetError(f"{path}: file missing")
    try:
        return pq.read_table(path)
    except Exception as err:  # pyarrow raises ArrowInvalid / OSError for damaged files
        raise DatasetError(f"{path}: cannot read parquet ({err})") from err


def _decode_images(col, path: Path, key: str) -> np.ndarray:
    """LeRobot image features: a struct {bytes, path} per row holding an encoded PNG/JPEG."""
    import io

    from PIL import Image

    out = []
    for n, item in enumerate(col.to_pylist()):
        data = item.get("bytes") if isinstance(item, dict) else item
        if data is None and isinstance(item, dict) and item.get("path"):
            data = (path.parent / item["path"]).read_bytes()
        try:
            out.append(np.asarray(Image.open(io.BytesIO(data)).convert("RGB")))
        except Exception as err:
            raise DatasetError(f"{path}: row {n}, key {key!r}: cannot decode image "
                               f"({err})") from err
    return np.stack(out)


@dataclass
class EpisodeInfo:
    index: int
    length: int
    tasks: list[str]
    record: dict


class LeRobotDataset:
    """Read-only view of a LeRobot v2.1 or v3.0 dataset directory."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        info_path = self.root / "meta/info.json"
        if not info_path.is_file():
            raise DatasetError(f"{info_path}: missing; is {self.root} a LeRobot dataset?")
        try:
            self.info = json.loads(info_path.read_text())
        except json.JSONDecodeError as err:
            raise DatasetError(f"{info_path}: not valid JSON ({err})") from err
        self.version = str(self.info.get("codebase_version", ""))
        if self.version not in ("v2.1", "v3.0"):
            raise DatasetError(f"{info_path}: codebase_version expected 'v2.1' or 'v3.0', got "
                               f"{self.version!r}")
        for key in ("fps", "features", "total_episodes"):
            if key not in self.info:
                raise DatasetError(f"{info_path}: missing key {key!r}")
        self.fps = int(self.info["fps"])
        self.features: dict[str, dict] = self.info["features"]
        try:
            self.modality = read_modality(self.root, self.features)
        except ModalityError as err:
            raise DatasetError(str(err)) from err
        self.episodes = self._v3_episodes() if self.version == "v3.0" else self._v21_episodes()
        self._data_cache: dict[Path, dict[str, np.ndarray]] = {}

    def feature(self, key: str) -> dict | None:
        """A column's feature, or for a modality key (`action.motion_token`) the feature of
        the slice it names; None if the dataset has neither."""
        if key in self.features:
            return self.features[key]
        part = self._slice(key)
        if part is None:
            return None
        return {**self.features[part.column], "shape": [part.width], "names": None,
                "slice_of": part.column}

    def _slice(self, key: str) -> Slice | None:
        if key in self.features:
            return None
        part = modality_slice(self.modality, key)
        if part is None and key == MOTION_TOKEN_KEY and not self.modality.get("action") \
                and "action" in self.features:
            # a LeRobot dataset with one `action` and no modality.json: the action is the
            # motion tokens (its width is checked against the policy's like any other)
            width = int(np.prod(self.features["action"].get("shape", [1])))
            part = Slice("action", 0, width)
        return part

    @property
    def video_keys(self) -> list[str]:
        return [k for k, f in self.features.items() if f.get("dtype") == "video"]

    @property
    def tasks(self) -> list[str]:
        return sorted({t for e in self.episodes for t in e.tasks})

    def task_table(self) -> list[str] | None:
        """Task texts by `task_index` (meta/tasks.parquet or tasks.jsonl); None if absent."""
        if self.version == "v3.0":
            path = self.root / "meta/tasks.parquet"
            if not path.is_file():
                return None
            rows = _read_table(path).to_pylist()
        else:
            path = self.root / "meta/tasks.jsonl"
            if not path.is_file():
                return None
            try:
                rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
            except json.JSONDecodeError as err:
                raise DatasetError(f"{path}: not valid JSON ({err})") from err
        table: dict[int, str] = {}
        for n, row in enumerate(rows):
            if "task_index" not in row:
                raise DatasetError(f"{path}: row {n} has no 'task_index'")
            table[int(row["task_index"])] = str(row.get("task", ""))
        return [table.get(i, "") for i in range(max(table) + 1)] if table else []

    def _v3_episodes(self) -> list[EpisodeInfo]:
        files = sorted((self.root / "meta/episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise DatasetError(f"{self.root / 'meta/episodes'}: no episode files")
        rows = []
        for f in files:
            rows += _read_table(f).to_pylist()
        return [EpisodeInfo(int(r["episode_index"]), int(r["length"]), list(r["tasks"]), r)
                for r in sorted(rows, key=lambda r: r["episode_index"])]

    def _v21_episodes(self) -> list[EpisodeInfo]:
        path = self.root / "meta/episodes.jsonl"
        if not path.is_file():
            raise DatasetError(f"{path}: missing")
        out = []
        for n, line in enumerate(path.read_text().splitlines()):
            if not line.strip():
                continue
            try:
                r = json.loads(line)
            except json.JSONDecodeError as err:
                raise DatasetError(f"{path}:{n + 1}: not valid JSON ({err})") from err
            out.append(EpisodeInfo(int(r["episode_index"]), int(r["length"]), list(r["tasks"]),
                                   r))
        return out

    def data_file(self, ep: EpisodeInfo) -> Path:
        if self.version == "v3.0":
            return self.root / self.info["data_path"].format(
                chunk_index=ep.record["data/chunk_index"], file_index=ep.record["data/file_index"])
        chunk = ep.index // int(self.info.get("chunks_size", 1000))
        return self.root / self.info.get("data_path", V21_DATA).format(
            episode_chunk=chunk, episode_index=ep.index)

    def _columns(self, path: Path) -> dict[str, np.ndarray]:
        if path not in self._data_cache:
            table = _read_table(path)
            cols = {}
            for name in table.column_names:
                col = table.column(name).combine_chunks()
                if self.features.get(name, {}).get("dtype") == "image":
                    cols[name] = _decode_images(col, path, name)
                elif hasattr(col, "flatten") and hasattr(col.type, "value_type"):  # lists
                    flat = col.flatten().to_numpy(zero_copy_only=False)
                    cols[name] = flat.reshape(len(col), -1) if len(col) else flat
                else:
                    cols[name] = col.to_numpy(zero_copy_only=False)
            self._data_cache = {path: cols}  # one file at a time: bounded memory
        return self._data_cache[path]

    def load_episode(self, i: int, keys: list[str] | None = None) -> dict[str, np.ndarray]:
        """Arrays (T, ...) of one episode; video keys decoded to (T, H, W, 3) uint8. Keys are
        columns, or modality keys (`action.motion_token`) read as their slice of a column.
        None: every column."""
        ep = self.episodes[i]
        keys = keys or list(self.features)
        unknown = sorted(k for k in keys if self.feature(k) is None)
        if unknown:
            sliced = [f"{kind}.{name}" for kind in ("state", "action")
                      for name in self.modality.get(kind, {})]
            raise DatasetError(f"{self.root}: episode {ep.index}: unknown keys {unknown}; "
                               f"features are {sorted(self.features)}"
                               + (f", modality keys {sliced}" if sliced else ""))
        out = {key: self._video(ep, key) for key in keys if key in self.video_keys}
        if len(out) == len(keys):  # videos only: the data file need not be read
            return out
        path = self.data_file(ep)
        cols = self._columns(path)
        if self.version == "v3.0":
            lo, hi = ep.record["dataset_from_index"], ep.record["dataset_to_index"]
            sel = (cols["index"] >= lo) & (cols["index"] < hi)
        else:
            sel = np.ones(len(cols["index"]), dtype=bool)
        for key in keys:
            if key in out:
                continue
            part = self._slice(key)
            column = key if part is None else part.column
            if column not in cols:
                raise DatasetError(f"{path}: episode {ep.index}: column {column!r} missing")
            arr = cols[column][sel]
            if part is not None:
                arr = arr.reshape(len(arr), -1)[:, part.start:part.end]
            shape = list(self.feature(key).get("shape", []))
            want = (ep.length,) if shape in ([], [1]) else (ep.length, *shape)  # scalars: (T,)
            if arr.shape != want and arr.size == int(np.prod(want)) and len(arr) == want[0]:
                arr = arr.reshape(want)  # multi-dimensional features stored flat
            if arr.shape != want:
                raise DatasetError(f"{path}: episode {ep.index}, key {key!r}: expected shape "
                                   f"{tuple(want)}, got {arr.shape}")
            out[key] = arr
        return out

    def video_frames(self, i: int, key: str, start: int, stop: int) -> np.ndarray:
        """Frames [start, stop) of episode `i`'s camera `key`, (stop - start, H, W, 3) uint8:
        a segment decoded from the keyframe before it, not the whole episode."""
        ep = self.episodes[i]
        if not 0 <= start < stop <= ep.length:
            raise DatasetError(f"{self.root}: episode {ep.index}, key {key!r}: frames "
                               f"[{start}, {stop}) outside the episode's {ep.length}")
        return self._video(ep, key, (start, stop))

    def _video(self, ep: EpisodeInfo, key: str,
               frames: tuple[int, int] | None = None) -> np.ndarray:
        if self.version == "v3.0":
            r = ep.record
            path = self.root / self.info["video_path"].format(
                video_key=key, chunk_index=r[f"videos/{key}/chunk_index"],
                file_index=r[f"videos/{key}/file_index"])
            start, end = r[f"videos/{key}/from_timestamp"], r[f"videos/{key}/to_timestamp"]
        else:
            chunk = ep.index // int(self.info.get("chunks_size", 1000))
            path = self.root / self.info.get("video_path", V21_VIDEO).format(
                episode_chunk=chunk, video_key=key, episode_index=ep.index)
            start, end = 0.0, None
        expected = ep.length
        if frames is not None:  # frame k of the episode sits at start + k / fps
            end = start + frames[1] / self.fps if frames[1] < ep.length else end
            start, expected = start + frames[0] / self.fps, frames[1] - frames[0]
        try:
            return decode_video(path, start, end, expected=expected)
        except VideoError as err:  # a DatasetError names the dataset, episode and key
            raise DatasetError(f"{self.root}: episode {ep.index}, key {key!r}: {err}") from err

    def stats(self) -> dict:
        path = self.root / "meta/stats.json"
        return json.loads(path.read_text()) if path.is_file() else {}
