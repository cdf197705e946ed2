"""Temporary files of the on-disk caches: written as `<stem>.tmp<pid>.npy` (or `.json`) and
renamed once whole, so a reader never sees half a file. A process killed mid-write leaves its
temporary behind; the next cache opened on that folder removes those whose writer is gone."""

from __future__ import annotations

import logging
import os
import re
from pathlib import Path

log = logging.getLogger(__name__)
_TMP = re.compile(r"\.tmp(\d+)$")


def temporary_path(path: Path) -> Path:
    """Where this process writes `path` before renaming it."""
    return path.with_name(f"{path.stem}.tmp{os.getpid()}{path.suffix}")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def remove_stale_temporaries(root: Path) -> int:
    """Delete the temporaries in `root` whose writing process no longer runs (a live writer's
    are kept: two runs may share a cache). Returns how many were removed."""
    removed = 0
    if not root.is_dir():
        return 0
    for path in root.iterdir():
        match = _TMP.search(path.stem)
        if match is None or not path.is_file() or _alive(int(match.group(1))):
            continue
        try:
            path.unlink()
            removed += 1
        except FileNotFoundError:  # another reader removed it first
            continue
    if removed:
        log.info("%s: removed %d temporary file(s) left by killed runs", root, removed)
    return removed
