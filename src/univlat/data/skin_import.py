"""Add a separately recorded skin stream to a LeRobot v3.0 dataset.

The skin runs at ~100 Hz from its own driver, beside the robot's 50 Hz recorder. Its recording
is a parquet file, one row per sample:

    episode_index  int64      the dataset episode the sample belongs to
    device         string     the skin device (a layout device name: torso, left_arm, ...)
    timestamp      float64    seconds on the episode's clock (the dataset's `timestamp`: 0 at
                              its first frame; samples before 0 are allowed)
    counts         list<uint8> the device's raw ADC counts, one per channel

Each frame gets, per device, the latest sample at or before its timestamp (as the robot's
loop reads the skin). The new dataset is a copy whose data files gain the
`observation.tactile.<device>` columns (videos copied byte for byte, not re-encoded), with the
features, per-episode statistics, `stats.json` and `meta/modality.json` updated. Per episode
and device it reports the samples, the samples dropped (gaps in the stream, counted in
nominal periods), and the frames whose sample is stale (older than `max_age`) or missing
(before the first sample; they take the first one).
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from univlat.data.lerobot import DatasetError, LeRobotDataset, _pa, _read_table
from univlat.data.lerobot_stats import StatsAccumulator, vector_stats, write_stats
from univlat.data.modality import MODALITY_FILE
from univlat.tactile.preprocess import latest_sample_index

STREAM_COLUMNS = ("episode_index", "device", "timestamp", "counts")
TACTILE_PREFIX = "observation.tactile."


@dataclass(frozen=True)
class SkinAlignment:
    """How one device's samples met one episode's frames."""

    episode: int
    device: str
    samples: int
    dropped: int  # samples missing from the stream, from its gaps
    stale: int  # frames whose latest sample is older than max_age
    missing: int  # frames before the first sample (given the first one)


def read_stream(path: str | Path) -> dict[tuple[int, str], tuple[np.ndarray, np.ndarray]]:
    """{(episode, device): (timestamps (N,), counts (N, C) uint8)}, sorted by time."""
    table = _read_table(Path(path))
    absent = [c for c in STREAM_COLUMNS if c not in table.column_names]
    if absent:
        raise DatasetError(f"{path}: skin stream columns {absent} missing; expected "
                           f"{list(STREAM_COLUMNS)}, got {table.column_names}")
    episodes = np.asarray(table.column("episode_index"))
    devices = np.asarray(table.column("device").to_pylist(), dtype=object)
    times = np.asarray(table.column("timestamp"), np.float64)
    counts = table.column("counts").to_pylist()
    out = {}
    for ep, dev in sorted({(int(e), str(d)) for e, d in zip(episodes, devices, strict=True)}):
        rows = np.flatnonzero((episodes == ep) & (devices == dev))
        widths = {len(counts[r]) for r in rows}
        if len(widths) != 1:
            raise DatasetError(f"{path}: episode {ep}, device {dev!r}: samples have "
                               f"{sorted(widths)} channels; expected one width")
        order = rows[np.argsort(times[rows], kind="stable")]
        values = np.asarray([counts[r] for r in order])
        if values.min() < 0 or values.max() > 255:
            raise DatasetError(f"{path}: episode {ep}, device {dev!r}: counts must be 8-bit "
                               f"(0..255), got {values.min()}..{values.max()}")
        out[(ep, dev)] = (times[order], values.astype(np.uint8))
    return out


def align(times: np.ndarray, counts: np.ndarray, frame_times: np.ndarray, max_age: float,
          rate_hz: float) -> tuple[np.ndarray, dict[str, int]]:
    """(T, C) counts at the frames (latest sample at or before each) and what went wrong."""
    idx, valid = latest_sample_index(times, frame_times)
    age = frame_times - times[idx]
    period = 1.0 / rate_hz
    gaps = np.diff(times)
    dropped = int(np.sum(np.maximum(np.round(gaps / period) - 1, 0)))
    return counts[idx], {"dropped": dropped, "stale": int(np.sum(valid & (age > max_age))),
                         "missing": int(np.sum(~valid))}


def add_skin(src: str | Path, stream: str | Path, out: str | Path, rate_hz: float = 100.0,
             max_age: float = 0.025, layout=None) -> list[SkinAlignment]:
    """Write a copy of `src` with the stream's devices as `observation.tactile.<device>`
    features (see the module text); the per episode and device report."""
    pa, pq = _pa()
    src, out = Path(src), Path(out)
    if out.exists():
        raise FileExistsError(f"{out}: already exists; refusing to overwrite a dataset")
    ds = LeRobotDataset(src)
    if ds.version != "v3.0":
        raise DatasetError(f"{src}: codebase_version {ds.version}; run `univlat data convert` "
                           f"first (add-skin writes v3.0)")
    samples = read_stream(stream)
    devices = sorted({d for _, d in samples})
    widths = {}
    for (ep, dev), (_, counts) in samples.items():
        if widths.setdefault(dev, counts.shape[1]) != counts.shape[1]:
            raise DatasetError(f"{stream}: device {dev!r} has {counts.shape[1]} channels in "
                               f"episode {ep} and {widths[dev]} before")
    for dev in devices:
        key = TACTILE_PREFIX + dev
        if key in ds.features:
            raise DatasetError(f"{src}: already has the feature {key!r}")
        if layout is not None:
            expected = layout.device(dev).channels if dev in layout.device_names else None
            if expected != widths[dev]:
                raise DatasetError(f"{stream}: device {dev!r}: layout {layout.name!r} expects "
                                   f"{expected} channels, the stream has {widths[dev]}")
    known = {e.index for e in ds.episodes}
    extra = sorted({ep for ep, _ in samples} - known)
    if extra:
        raise DatasetError(f"{stream}: samples for episodes {extra[:10]} the dataset does not "
                           f"have (it has {len(known)})")
    lacking = [(e.index, d) for e in ds.episodes for d in devices if (e.index, d) not in samples]
    if lacking:
        raise DatasetError(f"{stream}: no samples for (episode, device) {lacking[:10]}; every "
                           f"episode needs every device")

    tmp = out.parent / f".tmp-{out.name}-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        shutil.copytree(src, tmp)
        report, ep_stats = _rewrite_data(ds, tmp, samples, devices, rate_hz, max_age, pa, pq)
        _rewrite_meta(ds, tmp, devices, widths, ep_stats, pa, pq)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return report


def _rewrite_data(ds, tmp, samples, devices, rate_hz, max_age, pa, pq):
    """Each data file read once and written back with the skin columns added."""
    report: list[SkinAlignment] = []
    ep_stats: dict[int, dict[str, dict]] = {}
    by_file: dict[Path, list] = {}
    for ep in ds.episodes:
        by_file.setdefault(ds.data_file(ep), []).append(ep)
    for path, episodes in by_file.items():
        table = _read_table(path)
        ep_col = np.asarray(table.column("episode_index"))
        t_col = np.asarray(table.column("timestamp"), np.float64)
        columns = {dev: np.zeros((table.num_rows, samples[(episodes[0].index, dev)][1]
                                  .shape[1]), np.uint8) for dev in devices}
        for ep in episodes:
            rows = np.flatnonzero(ep_col == ep.index)
            for dev in devices:
                times, counts = samples[(ep.index, dev)]
                values, issues = align(times, counts, t_col[rows], max_age, rate_hz)
                columns[dev][rows] = values
                report.append(SkinAlignment(ep.index, dev, len(times), **issues))
                ep_stats.setdefault(ep.index, {})[TACTILE_PREFIX + dev] = vector_stats(values)
        for dev, values in columns.items():
            table = table.append_column(TACTILE_PREFIX + dev, pa.FixedSizeListArray.from_arrays(
                pa.array(values.ravel()), values.shape[1]))
        target = tmp / path.relative_to(ds.root)
        pq.write_table(table, target.with_suffix(".tmp"))
        os.replace(target.with_suffix(".tmp"), target)
    return report, ep_stats


def _rewrite_meta(ds, tmp, devices, widths, ep_stats, pa, pq):
    """Features, per-episode stats, stats.json and modality.json gain the skin keys."""
    info = json.loads((tmp / "meta/info.json").read_text())
    for dev in devices:
        info["features"][TACTILE_PREFIX + dev] = {"dtype": "uint8", "shape": [widths[dev]],
                                                   "names": None}
    (tmp / "meta/info.json").write_text(json.dumps(info, indent=2))
    accs = {TACTILE_PREFIX + d: StatsAccumulator() for d in devices}
    for path in sorted((tmp / "meta/episodes").glob("chunk-*/file-*.parquet")):
        rows = pq.read_table(path).to_pylist()
        for r in rows:
            for key, stats in ep_stats[int(r["episode_index"])].items():
                accs[key].add(stats)
                r.update({f"stats/{key}/{s}": v for s, v in stats.items()})
        pq.write_table(pa.Table.from_pylist(rows), path)
    write_stats(tmp, {**ds.stats(), **{k: a.result() for k, a in accs.items()}})
    modality_path = tmp / MODALITY_FILE
    if modality_path.is_file():
        modality = json.loads(modality_path.read_text())
        modality.setdefault("tactile", {}).update(
            {dev: {"original_key": TACTILE_PREFIX + dev} for dev in devices})
        modality_path.write_text(json.dumps(modality, indent=2))
