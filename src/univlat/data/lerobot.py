"""LeRobot datasets on disk: read v2.1 and v3.0, write v3.0 (pyarrow + PyAV, no lerobot needed).

v3.0 layout written here (one data file and one video file per key, chunk 000):
    meta/info.json            codebase_version "v3.0", fps, features, totals, path templates
    meta/stats.json           min/max/mean/std/count and q01/q10/q50/q90/q99 per feature
    meta/tasks.parquet        task (index) -> task_index
    meta/episodes/chunk-000/file-000.parquet   length, tasks, index ranges, video timestamps
    meta/modality.json        GR00T's slices of `action` / `observation.state` (when given)
    data/chunk-000/file-000.parquet            one row per frame
    videos/<key>/chunk-000/file-000.mp4        episodes back to back
A dataset is written under a temporary directory and renamed into place by `finalize()`, so an
interrupted write never leaves a dataset that looks complete.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from univlat.data.modality import (
    MODALITY_FILE,
    ModalityError,
    Slice,
    check_modality,
    modality_slice,
    read_modality,
)
from univlat.data.normalize import compute_stats
from univlat.data.video import DEFAULT_CODEC, VideoError, decode_video, encode_video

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


def _tasks_table(tasks: list[str]):
    """LeRobot reads tasks.parquet as a pandas frame indexed by the task text, with a
    `task_index` column; the pandas schema metadata says which column is the index."""
    pa, _ = _pa()
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": None},
        ],
    }
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()),
                      "task": pa.array(tasks, pa.string())})
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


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


def _stats(values: np.ndarray) -> dict[str, list]:
    s = compute_stats(values.reshape(len(values), -1))
    flat = values.reshape(len(values), -1).astype(np.float64)
    for q in (0.10, 0.50, 0.90):
        s[f"q{int(q * 100):02d}"] = np.quantile(flat, q, axis=0).tolist()
    return s


def _sampled_frames(frames: np.ndarray) -> np.ndarray:
    """The frames LeRobot's statistics look at: ~100 spread over the episode (all of a
    shorter one), sides above 300 px subsampled towards 150 px."""
    T = len(frames)
    count = max(min(100, T), min(int(T ** 0.75), 10_000))
    picked = frames[np.round(np.linspace(0, T - 1, count)).astype(int)]
    H, W = picked.shape[1:3]
    if max(H, W) >= 300:
        step = int(max(H, W) / 150)
        picked = picked[:, ::step, ::step]
    return picked


def image_stats(frames: np.ndarray) -> dict[str, list]:
    """Per-channel statistics of (T, H, W, 3) uint8 frames, as LeRobot writes them: values in
    [0, 1], each statistic shaped (3, 1, 1), `count` the number of frames sampled."""
    picked = _sampled_frames(np.asarray(frames))
    pixels = picked.reshape(-1, picked.shape[-1]).astype(np.float64) / 255.0  # (N*H*W, 3)
    s = _stats(pixels)
    out = {k: np.asarray(v).reshape(-1, 1, 1).tolist() for k, v in s.items() if k != "count"}
    out["count"] = [len(picked)]
    return out


def aggregate_image_stats(parts: list[dict[str, list]]) -> dict[str, list]:
    """Dataset statistics from per-episode ones: count-weighted mean, pooled variance, min and
    max; quantiles as the count-weighted mean of the episodes' (an approximation, as LeRobot's
    aggregation makes)."""
    w = np.array([p["count"][0] for p in parts], np.float64)
    arr = {k: np.stack([np.asarray(p[k], np.float64) for p in parts])
           for k in parts[0] if k != "count"}
    weights = (w / w.sum())[:, None, None, None]
    mean = (weights * arr["mean"]).sum(0)
    var = (weights * (arr["std"] ** 2 + (arr["mean"] - mean) ** 2)).sum(0)
    out = {"min": arr["min"].min(0), "max": arr["max"].max(0), "mean": mean,
           "std": np.sqrt(var)}
    out.update({k: (weights * v).sum(0) for k, v in arr.items() if k.startswith("q")})
    result = {k: v.tolist() for k, v in out.items()}
    result["count"] = [int(w.sum())]
    return result


class LeRobotWriter:
    """Write a LeRobot v3.0 dataset episode by episode.

    `features` follows LeRobot: {key: {"dtype": "float32"|"uint8"|"int64"|"bool"|"video",
    "shape": [...], "names": ...}}; video frames are passed as (T, H, W, 3) uint8.
    `modality` (GR00T's meta/modality.json) is checked against the features and written.
    """

    def __init__(self, root: str | Path, fps: int, features: dict[str, dict],
                 robot_type: str = "unitree_g1", codec: str = DEFAULT_CODEC,
                 modality: dict | None = None) -> None:
        self.root, self.fps, self.robot_type, self.codec = Path(root), fps, robot_type, codec
        if self.root.exists():
            raise FileExistsError(f"{self.root}: already exists; refusing to overwrite a dataset")
        self.features = {k: dict(v) for k, v in features.items()}
        for key in self.features:
            if key in AUTO_KEYS:
                raise DatasetError(f"feature {key!r} is added automatically; do not declare it")
        if modality is not None:
            try:
                check_modality(modality, self.features, "modality")
            except ModalityError as err:
                raise DatasetError(str(err)) from err
        self.modality = modality
        self.tmp = self.root.parent / f".tmp-{self.root.name}-{os.getpid()}"
        if self.tmp.exists():
            shutil.rmtree(self.tmp)
        self.tmp.mkdir(parents=True)
        self._columns: dict[str, list[np.ndarray]] = {k: [] for k in (*self.features, *AUTO_KEYS)}
        self._videos: dict[str, list[np.ndarray]] = {k: [] for k, f in self.features.items()
                                                     if f["dtype"] == "video"}
        self._episodes: list[dict] = []
        self._tasks: dict[str, int] = {}
        self._frames = 0

    def add_episode(self, frames: dict[str, np.ndarray], task: str) -> None:
        missing = sorted(set(self.features) - set(frames))
        if missing:
            raise DatasetError(f"episode {len(self._episodes)}: missing keys {missing}")
        T = len(next(iter(frames.values())))
        for key, feat in self.features.items():
            arr = np.asarray(frames[key])
            want = (T, *feat["shape"]) if feat["dtype"] != "video" else None
            if len(arr) != T or (want is not None and arr.shape != want):
                raise DatasetError(f"episode {len(self._episodes)}, key {key!r}: expected shape "
                                   f"{want or (T, 'H', 'W', 3)}, got {arr.shape}")
        ep = len(self._episodes)
        task_index = self._tasks.setdefault(task, len(self._tasks))
        record = {"episode_index": ep, "tasks": [task], "length": T,
                  "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
                  "data/chunk_index": 0, "data/file_index": 0,
                  "dataset_from_index": self._frames, "dataset_to_index": self._frames + T}
        for key in self._videos:
            start = sum(len(v) for v in self._videos[key]) / self.fps
            self._videos[key].append(np.asarray(frames[key], dtype=np.uint8))
            record.update({f"videos/{key}/chunk_index": 0, f"videos/{key}/file_index": 0,
                           f"videos/{key}/from_timestamp": start,
                           f"videos/{key}/to_timestamp": start + T / self.fps})
        for key in self.features:
            if key not in self._videos:
                self._columns[key].append(np.asarray(frames[key]))
        self._columns["timestamp"].append(np.arange(T, dtype=np.float32) / self.fps)
        self._columns["frame_index"].append(np.arange(T, dtype=np.int64))
        self._columns["episode_index"].append(np.full(T, ep, np.int64))
        self._columns["index"].append(np.arange(self._frames, self._frames + T, dtype=np.int64))
        self._columns["task_index"].append(np.full(T, task_index, np.int64))
        for key in self.features:
            stats = (image_stats(frames[key]) if key in self._videos
                     else _stats(np.asarray(frames[key], dtype=np.float64)))
            for stat, v in stats.items():
                record[f"stats/{key}/{stat}"] = v
        self._episodes.append(record)
        self._frames += T

    def finalize(self) -> Path:
        pa, pq = _pa()
        if not self._episodes:
            raise DatasetError(f"{self.root}: no episodes were added")
        data = {}
        for key, parts in self._columns.items():
            if key in self._videos:
                continue
            arr = np.concatenate(parts)
            if arr.ndim > 1:  # one fixed-size list per row, as LeRobot's vector features
                arr = arr.reshape(len(arr), -1)
                data[key] = pa.FixedSizeListArray.from_arrays(pa.array(arr.ravel()), arr.shape[1])
            else:
                data[key] = pa.array(arr)
        (self.tmp / "data/chunk-000").mkdir(parents=True)
        pq.write_table(pa.table(data), self.tmp / "data/chunk-000/file-000.parquet")
        stats = {key: _stats(np.concatenate(self._columns[key]).astype(np.float64))
                 for key in self.features if key not in self._videos}
        for key, parts in self._videos.items():
            frames = np.concatenate(parts)
            info = encode_video(self.tmp / V3_VIDEO.format(video_key=key, chunk_index=0,
                                                           file_index=0), frames, self.fps,
                                self.codec)
            self.features[key]["info"] = info
            stats[key] = aggregate_image_stats([
                {k.split("/")[-1]: v for k, v in e.items() if k.startswith(f"stats/{key}/")}
                for e in self._episodes])
        (self.tmp / "meta/episodes/chunk-000").mkdir(parents=True)
        episodes = {k: [e[k] for e in self._episodes] for k in self._episodes[0]}
        pq.write_table(pa.table(episodes), self.tmp / "meta/episodes/chunk-000/file-000.parquet")
        tasks = sorted(self._tasks, key=self._tasks.get)
        pq.write_table(_tasks_table(tasks), self.tmp / "meta/tasks.parquet")
        (self.tmp / "meta/stats.json").write_text(json.dumps(stats))
        features = dict(self.features)
        features.update({"timestamp": {"dtype": "float32", "shape": [1], "names": None},
                         **{k: {"dtype": "int64", "shape": [1], "names": None}
                            for k in AUTO_KEYS[1:]}})
        info = {"codebase_version": "v3.0", "robot_type": self.robot_type,
                "total_episodes": len(self._episodes), "total_frames": self._frames,
                "total_tasks": len(tasks), "chunks_size": 1000, "data_files_size_in_mb": 100,
                "video_files_size_in_mb": 200, "fps": self.fps,
                "splits": {"train": f"0:{len(self._episodes)}"}, "data_path": V3_DATA,
                "video_path": V3_VIDEO if self._videos else None, "features": features}
        (self.tmp / "meta/info.json").write_text(json.dumps(info, indent=2))
        if self.modality is not None:
            (self.tmp / MODALITY_FILE).write_text(json.dumps(self.modality, indent=2))
        os.replace(self.tmp, self.root)
        return self.root

    def abort(self) -> None:
        shutil.rmtree(self.tmp, ignore_errors=True)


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
        return None if key in self.features else modality_slice(self.modality, key)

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
        path = self.data_file(ep)
        cols = self._columns(path)
        if self.version == "v3.0":
            lo, hi = ep.record["dataset_from_index"], ep.record["dataset_to_index"]
            sel = (cols["index"] >= lo) & (cols["index"] < hi)
        else:
            sel = np.ones(len(cols["index"]), dtype=bool)
        out = {}
        for key in keys:
            if key in self.video_keys:
                out[key] = self._video(ep, key)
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

    def _video(self, ep: EpisodeInfo, key: str) -> np.ndarray:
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
        try:
            return decode_video(path, start, end, expected=ep.length)
        except VideoError as err:  # a DatasetError names the dataset, episode and key
            raise DatasetError(f"{self.root}: episode {ep.index}, key {key!r}: {err}") from err

    def stats(self) -> dict:
        path = self.root / "meta/stats.json"
        return json.loads(path.read_text()) if path.is_file() else {}
