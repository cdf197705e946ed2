"""The results file: one JSON line per closed-loop rollout, appended as rollouts finish.

A line carries task, variant, backbone, seed (training seed), checkpoint, episode (evaluation
seed), success, stages, stage_score, reason, metrics, chunk counts (validity check) and timings.
Each append is flushed and fsynced, so an interrupted run loses at most the rollout in flight,
and `done_keys` lets a runner skip what is already there. A torn last line (power cut mid-write)
is ignored on reading, with a warning.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)
REQUIRED = ("task", "variant", "seed", "episode", "success")
KEY_FIELDS = ("task", "variant", "backbone", "seed", "episode")


def rollout_key(record: dict[str, Any]) -> tuple:
    return tuple(record.get(k, "embedded" if k == "backbone" else None) for k in KEY_FIELDS)


class ResultsLog:
    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    def append(self, record: dict[str, Any]) -> None:
        missing = [k for k in REQUIRED if k not in record]
        if missing:
            raise KeyError(f"results record: missing {missing}; got keys {sorted(record)}")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        line = json.dumps(record, default=float) + "\n"
        with self.path.open("a") as f:
            f.write(line)
            f.flush()
            os.fsync(f.fileno())

    def read(self) -> list[dict[str, Any]]:
        return read_results(self.path)

    def done_keys(self) -> set[tuple]:
        return {rollout_key(r) for r in self.read()} if self.path.exists() else set()


def read_results(paths: str | Path | Iterable[str | Path]) -> list[dict[str, Any]]:
    """Records of one or more results files; later duplicates of a rollout replace earlier."""
    if isinstance(paths, str | Path):
        paths = [paths]
    by_key: dict[tuple, dict] = {}
    for path in map(Path, paths):
        if not path.is_file():
            raise FileNotFoundError(f"results file {path}: not found")
        lines = path.read_text().splitlines()
        for n, line in enumerate(lines, 1):
            if not line.strip():
                continue
            try:
                record = json.loads(line)
            except json.JSONDecodeError as err:
                if n == len(lines):
                    log.warning("%s: ignoring a torn last line (%s)", path, err)
                    continue
                raise ValueError(f"{path}:{n}: not JSON ({err})") from err
            missing = [k for k in REQUIRED if k not in record]
            if missing:
                raise ValueError(f"{path}:{n}: record misses {missing}")
            by_key[rollout_key(record)] = record
    return list(by_key.values())
