"""A run killed mid-write leaves `<stem>.tmp<pid>.npy` in a cache; the next one removes it,
but never a live writer's temporary nor a finished cache file."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np

from univlat.data.cache_files import remove_stale_temporaries, temporary_path
from univlat.data.column_cache import ColumnCache


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_temporaries_of_dead_writers_are_removed_and_the_rest_kept(tmp_path):
    dead = tmp_path / f"abc.tmp{_dead_pid()}.npy"
    live = temporary_path(tmp_path / "def.npy")
    done = tmp_path / "0123.npy"
    meta = tmp_path / f"read-ff.tmp{_dead_pid()}.json"
    for p in (dead, live, done, meta):
        np.save(p, np.zeros(3)) if p.suffix == ".npy" else p.write_text("{}")
    assert live.name == f"def.tmp{os.getpid()}.npy"
    assert remove_stale_temporaries(tmp_path) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([live.name, done.name])


def test_opening_a_column_cache_sweeps_its_folder(tmp_path):
    dead = tmp_path / f"abc.tmp{_dead_pid()}.npy"
    np.save(dead, np.zeros(3))
    ColumnCache(tmp_path, "settings")
    assert not dead.exists()
    assert remove_stale_temporaries(tmp_path / "missing") == 0
