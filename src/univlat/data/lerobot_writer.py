"""Write LeRobot v3.0 datasets episode by episode, holding one episode at a time.

Files roll over at LeRobot's thresholds, recorded in `info.json`:
  - a data file takes episodes (one parquet row group each) until its size plus the episode's,
    estimated at the file's bytes per frame so far, reaches `data_files_size_in_mb` (MiB);
    that is LeRobot 0.6.1's rule;
  - a video file (one per camera) is encoded continuously; it rolls when its bytes plus the
    episode's estimated bytes reach `video_files_size_in_mb`. LeRobot encodes each episode
    to a temporary file first and measures it; we estimate it from the file's bytes per
    frame so far, so no episode is encoded twice. Every episode starts on a keyframe, and its
    `from/to_timestamp` are relative to its file.
  - file indices count up to `chunks_size`, then the next chunk starts at file 0.
Statistics are LeRobot's: per episode (in the episodes parquet, for every feature and the
automatic keys) and for the dataset combined from them (`lerobot_stats`).
A dataset is written under a temporary directory and renamed into place by `finalize()`, so an
interrupted write never leaves a dataset that looks complete.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np

from univlat.data.lerobot import AUTO_KEYS, V3_DATA, V3_VIDEO, DatasetError, _pa
from univlat.data.lerobot_stats import StatsAccumulator, image_stats, vector_stats
from univlat.data.modality import MODALITY_FILE, ModalityError, check_modality
from univlat.data.video import DEFAULT_CODEC, VideoStreamWriter

MIB = 1024 * 1024
EPISODES_PER_ROW_GROUP = 10  # as LeRobot's metadata buffer
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
AUTO_FEATURES = {"timestamp": {"dtype": "float32", "shape": [1], "names": None},
                 **{k: {"dtype": "int64", "shape": [1], "names": None} for k in AUTO_KEYS[1:]}}


def next_file(chunk: int, file: int, chunks_size: int) -> tuple[int, int]:
    """The (chunk, file) after this one: files count up to `chunks_size` within a chunk."""
    return (chunk + 1, 0) if file + 1 >= chunks_size else (chunk, file + 1)


def tasks_table(tasks: list[str]):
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


class _RollingParquet:
    """Row groups appended to `template`'s files, a new file once the size rule says so."""

    def __init__(self, root: Path, template: str, limit_mb: float, chunks_size: int) -> None:
        self.root, self.template, self.limit, self.chunks_size = root, template, limit_mb, \
            chunks_size
        self.chunk = self.file = 0
        self._writer = None
        self._rows = 0  # rows in the open file
        self.files: list[Path] = []

    def _path(self) -> Path:
        return self.root / self.template.format(chunk_index=self.chunk, file_index=self.file)

    def place(self, rows: int) -> tuple[int, int]:
        """Where the next `rows` rows go: the open file, or the next one if they would make
        it reach the limit."""
        if self._writer is not None and self._rows:
            size = os.path.getsize(self._path()) / MIB
            if size + size / self._rows * rows >= self.limit:
                self.close()
                self.chunk, self.file = next_file(self.chunk, self.file, self.chunks_size)
        return self.chunk, self.file

    def write(self, table) -> None:
        _, pq = _pa()
        if self._writer is None:
            path = self._path()
            path.parent.mkdir(parents=True, exist_ok=True)
            self._writer = pq.ParquetWriter(path, table.schema, compression="snappy")
            self._rows = 0
            self.files.append(path)
        self._writer.write_table(table)
        self._rows += table.num_rows

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None


class _RollingVideo:
    """One camera's video files: episodes encoded back to back, a new file at the limit."""

    def __init__(self, root: Path, key: str, fps: int, codec: str, limit_mb: float,
                 chunks_size: int) -> None:
        self.root, self.key, self.fps, self.codec = root, key, fps, codec
        self.limit, self.chunks_size = limit_mb, chunks_size
        self.chunk = self.file = 0
        self._writer: VideoStreamWriter | None = None
        self.info: dict | None = None

    def add(self, frames: np.ndarray) -> dict:
        """Encode one episode; its record entries (file indices and timestamps)."""
        w = self._writer
        if w is not None and w.encoded:
            size = w.bytes / MIB
            if size + size / w.encoded * len(frames) >= self.limit:
                self._close()
                self.chunk, self.file = next_file(self.chunk, self.file, self.chunks_size)
        if self._writer is None:
            self._writer = VideoStreamWriter(
                self.root / V3_VIDEO.format(video_key=self.key, chunk_index=self.chunk,
                                            file_index=self.file), self.fps, self.codec)
        start = self._writer.frames / self.fps
        self._writer.write(frames, keyframe_first=True)
        k = f"videos/{self.key}"
        return {f"{k}/chunk_index": self.chunk, f"{k}/file_index": self.file,
                f"{k}/from_timestamp": start, f"{k}/to_timestamp": start + len(frames) / self.fps}

    def _close(self) -> None:
        if self._writer is not None:
            info = self._writer.close()
            self.info = self.info or info
            self._writer = None

    def close(self) -> dict:
        self._close()
        return self.info

    def abort(self) -> None:
        if self._writer is not None:
            self._writer.abort()
            self._writer = None


def _arrow_column(arr: np.ndarray, dtype: str):
    """A feature's values as an arrow column of its declared dtype (vectors: fixed-size lists,
    multi-dimensional features flattened per row)."""
    pa, _ = _pa()
    try:
        arr = arr.astype(np.dtype(dtype), copy=False)
    except TypeError as err:
        raise DatasetError(f"feature dtype {dtype!r} is not a numeric dtype") from err
    if arr.ndim > 1:
        flat = arr.reshape(len(arr), -1)
        return pa.FixedSizeListArray.from_arrays(pa.array(flat.ravel()), flat.shape[1])
    return pa.array(arr)


def _stats_entries(stats: dict[str, list]) -> dict[str, list]:
    """One parquet type per statistic whatever the feature's dtype: floats, count an int."""
    return {k: [int(c) for c in v] if k == "count" else np.asarray(v, np.float64).tolist()
            for k, v in stats.items()}


class LeRobotWriter:
    """Write a LeRobot v3.0 dataset episode by episode (see the module text).

    `features` follows LeRobot: {key: {"dtype": "float32"|"uint8"|"int64"|"bool"|"video",
    "shape": [...], "names": ...}}; video frames are passed as (T, H, W, 3) uint8.
    `modality` (GR00T's meta/modality.json) is checked against the features and written.
    """

    def __init__(self, root: str | Path, fps: int, features: dict[str, dict],
                 robot_type: str = "unitree_g1", codec: str = DEFAULT_CODEC,
                 modality: dict | None = None, data_files_size_in_mb: float = 100,
                 video_files_size_in_mb: float = 200, chunks_size: int = 1000) -> None:
        self.root, self.fps, self.robot_type, self.codec = Path(root), fps, robot_type, codec
        if self.root.exists():
            raise FileExistsError(f"{self.root}: already exists; refusing to overwrite a dataset")
        self.features = {k: dict(v) for k, v in features.items()}
        for key in self.features:
            if key in AUTO_KEYS:
                raise DatasetError(f"feature {key!r} is added automatically; do not declare it")
        for name, value in (("data_files_size_in_mb", data_files_size_in_mb),
                            ("video_files_size_in_mb", video_files_size_in_mb),
                            ("chunks_size", chunks_size)):
            if not value > 0:
                raise DatasetError(f"{name}: expected a positive number, got {value!r}")
        if modality is not None:
            try:
                check_modality(modality, self.features, "modality")
            except ModalityError as err:
                raise DatasetError(str(err)) from err
        self.modality = modality
        self.limits = {"chunks_size": int(chunks_size),
                       "data_files_size_in_mb": data_files_size_in_mb,
                       "video_files_size_in_mb": video_files_size_in_mb}
        self.tmp = self.root.parent / f".tmp-{self.root.name}-{os.getpid()}"
        if self.tmp.exists():
            shutil.rmtree(self.tmp)
        self.tmp.mkdir(parents=True)
        self.video_keys = [k for k, f in self.features.items() if f["dtype"] == "video"]
        self._data = _RollingParquet(self.tmp, V3_DATA, data_files_size_in_mb, chunks_size)
        self._episodes_meta = _RollingParquet(self.tmp, EPISODES_PATH, data_files_size_in_mb,
                                              chunks_size)
        self._videos = {k: _RollingVideo(self.tmp, k, fps, codec, video_files_size_in_mb,
                                         chunks_size) for k in self.video_keys}
        self._stats = {k: StatsAccumulator() for k in (*self.features, *AUTO_KEYS)}
        self._tasks: dict[str, int] = {}
        self._records: list[dict] = []
        self.episodes = 0
        self.frames = 0

    def add_episode(self, frames: dict[str, np.ndarray], task: str) -> None:
        pa, _ = _pa()
        ep = self.episodes
        missing = sorted(set(self.features) - set(frames))
        if missing:
            raise DatasetError(f"episode {ep}: missing keys {missing}")
        T = len(next(iter(frames.values())))
        arrays = {}
        for key, feat in self.features.items():
            arr = np.asarray(frames[key])
            want = (T, *feat["shape"]) if feat["dtype"] != "video" else None
            if len(arr) != T or (want is not None and arr.shape != want):
                raise DatasetError(f"episode {ep}, key {key!r}: expected shape "
                                   f"{want or (T, 'H', 'W', 3)}, got {arr.shape}")
            arrays[key] = arr
        task_index = self._tasks.setdefault(task, len(self._tasks))
        auto = {"timestamp": np.arange(T, dtype=np.float32) / self.fps,
                "frame_index": np.arange(T, dtype=np.int64),
                "episode_index": np.full(T, ep, np.int64),
                "index": np.arange(self.frames, self.frames + T, dtype=np.int64),
                "task_index": np.full(T, task_index, np.int64)}
        columns = {k: _arrow_column(v, self.features[k]["dtype"])
                   for k, v in arrays.items() if k not in self._videos}
        columns.update({k: pa.array(v) for k, v in auto.items()})
        chunk, file = self._data.place(T)
        self._data.write(pa.table(columns))
        record = {"episode_index": ep, "tasks": [task], "length": T,
                  "data/chunk_index": chunk, "data/file_index": file,
                  "dataset_from_index": self.frames, "dataset_to_index": self.frames + T}
        for key, video in self._videos.items():
            record.update(video.add(np.asarray(arrays[key], dtype=np.uint8)))
        for key, values in {**arrays, **auto}.items():
            stats = image_stats(values) if key in self._videos else vector_stats(values)
            self._stats[key].add(stats)
            record.update({f"stats/{key}/{s}": v for s, v in _stats_entries(stats).items()})
        self._records.append(record)
        if len(self._records) >= EPISODES_PER_ROW_GROUP:
            self._flush_records()
        self.episodes += 1
        self.frames += T

    def _flush_records(self) -> None:
        """Episode records go to the episodes parquet a row group of several at a time (one
        per episode would spend more on the per-column metadata than on the records)."""
        pa, _ = _pa()
        if not self._records:
            return
        chunk, file = self._episodes_meta.place(len(self._records))
        for r in self._records:
            r["meta/episodes/chunk_index"], r["meta/episodes/file_index"] = chunk, file
        self._episodes_meta.write(pa.Table.from_pylist(self._records))
        self._records = []

    def finalize(self) -> Path:
        _, pq = _pa()
        if not self.episodes:
            raise DatasetError(f"{self.root}: no episodes were added")
        self._data.close()
        self._flush_records()
        self._episodes_meta.close()
        for key, video in self._videos.items():
            self.features[key]["info"] = video.close()
        stats = {key: acc.result() for key, acc in self._stats.items()}
        tasks = sorted(self._tasks, key=self._tasks.get)
        pq.write_table(tasks_table(tasks), self.tmp / "meta/tasks.parquet")
        (self.tmp / "meta/stats.json").write_text(json.dumps(stats))
        info = {"codebase_version": "v3.0", "robot_type": self.robot_type,
                "total_episodes": self.episodes, "total_frames": self.frames,
                "total_tasks": len(tasks), **self.limits, "fps": self.fps,
                "splits": {"train": f"0:{self.episodes}"}, "data_path": V3_DATA,
                "video_path": V3_VIDEO if self._videos else None,
                "features": {**self.features, **AUTO_FEATURES}}
        (self.tmp / "meta/info.json").write_text(json.dumps(info, indent=2))
        if self.modality is not None:
            (self.tmp / MODALITY_FILE).write_text(json.dumps(self.modality, indent=2))
        os.replace(self.tmp, self.root)
        return self.root

    def abort(self) -> None:
        self._data.close()
        self._episodes_meta.close()
        for video in self._videos.values():
            video.abort()
        shutil.rmtree(self.tmp, ignore_errors=True)
