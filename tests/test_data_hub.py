"""Hub repo ids as datasets: resolved through a local Hugging Face cache made here (the hub
cannot be reached from the test machines), with clear errors when a repo is not there."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from univlat.data.hub import resolve_dataset
from univlat.data.lerobot import DatasetError, LeRobotDataset

pytest.importorskip("huggingface_hub")
pytest.importorskip("pyarrow")

COMMIT = "0123456789abcdef0123456789abcdef01234567"


@pytest.fixture()
def cache(tmp_path):
    """A hub cache holding `alice/g1-skin` at COMMIT, with `main` and the `v3.0` tag on it."""
    from univlat.data.lerobot_writer import LeRobotWriter

    w = LeRobotWriter(tmp_path / "ds", 50, {
        "observation.state": {"dtype": "float32", "shape": [3], "names": None},
        "action": {"dtype": "float32", "shape": [2], "names": None}})
    w.add_episode({"observation.state": np.zeros((10, 3), np.float32),
                   "action": np.ones((10, 2), np.float32)}, "hug the person")
    w.finalize()
    repo = tmp_path / "hub/datasets--alice--g1-skin"
    shutil.copytree(tmp_path / "ds", repo / "snapshots" / COMMIT)
    (repo / "refs").mkdir()
    for ref in ("main", "v3.0"):
        (repo / "refs" / ref).write_text(COMMIT)
    return tmp_path / "hub"


def test_a_directory_is_itself(tmp_path):
    assert resolve_dataset(tmp_path) == tmp_path


@pytest.mark.parametrize("spec", ["alice/g1-skin", "alice/g1-skin@v3.0",
                                  f"alice/g1-skin@{COMMIT}"])
def test_repo_ids_resolve_to_the_cached_snapshot(cache, spec):
    path = resolve_dataset(spec, cache_dir=cache, offline=True)
    assert path == cache / "datasets--alice--g1-skin/snapshots" / COMMIT
    assert LeRobotDataset(path).episodes[0].length == 10


def test_a_repo_not_in_the_cache_offline_is_named(cache):
    with pytest.raises(DatasetError, match=r"the hub dataset 'alice/other' is not in the local "
                                           r"Hugging Face cache .*offline"):
        resolve_dataset("alice/other", cache_dir=cache, offline=True)
    with pytest.raises(DatasetError, match=r"'alice/g1-skin' at revision 'v9' is not in"):
        resolve_dataset("alice/g1-skin@v9", cache_dir=cache, offline=True)


def test_a_missing_directory_that_cannot_be_a_repo_id_is_left_to_the_reader(tmp_path):
    missing = tmp_path / "a" / "b"
    assert resolve_dataset(str(missing)) == missing
    with pytest.raises(DatasetError, match=r"meta/info\.json: missing"):
        LeRobotDataset(resolve_dataset(str(missing)))


def test_the_cli_reads_a_hub_dataset_from_the_cache(cache, monkeypatch, capsys):
    from univlat.cli import main

    monkeypatch.setenv("HF_HUB_CACHE", str(cache))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    assert main(["data", "info", "alice/g1-skin"]) == 0
    assert "| hug the person | 1 | 10 |" in capsys.readouterr().out
