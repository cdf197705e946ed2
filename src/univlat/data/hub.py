"""Datasets named by a Hugging Face hub repo id (`user/name`, optionally `@revision`) as well as
by a directory: resolved through the local Hugging Face cache, downloaded when a network is
there, and a clear error naming the repo when it is neither cached nor reachable."""

from __future__ import annotations

import logging
import os
import re
from pathlib import Path

from univlat.data.lerobot import DatasetError

log = logging.getLogger(__name__)
REPO_ID = re.compile(r"^(?P<repo>[A-Za-z0-9][\w.-]*/[\w.-]+)(?:@(?P<revision>[\w./-]+))?$")


def _offline() -> bool:
    return os.environ.get("HF_HUB_OFFLINE", "").strip().lower() in ("1", "true", "yes", "on")


def resolve_dataset(spec: str | Path, cache_dir: str | Path | None = None,
                    offline: bool | None = None) -> Path:
    """A dataset directory for `spec`: the directory itself if it exists (or if `spec` cannot
    be a repo id), else the snapshot of the hub dataset `user/name[@revision]` (the cache
    first, then a download unless `offline` or HF_HUB_OFFLINE). `cache_dir` defaults to
    HF_HUB_CACHE, else the hub's own."""
    path = Path(spec)
    if path.exists():
        return path
    match = REPO_ID.match(str(spec))
    if match is None:  # a missing directory: the dataset reader names what is missing
        return path
    repo, revision = match["repo"], match["revision"]
    try:
        from huggingface_hub import snapshot_download
    except ImportError as err:
        raise ImportError("hub datasets need huggingface_hub: pip install huggingface_hub") \
            from err
    cache_dir = cache_dir or os.environ.get("HF_HUB_CACHE")
    offline = _offline() if offline is None else offline
    where = f" at revision {revision!r}" if revision else ""
    try:
        return Path(snapshot_download(repo, repo_type="dataset", revision=revision,
                                      cache_dir=cache_dir, local_files_only=True))
    except Exception as cached_err:  # not cached (or only partly): the hub, if allowed
        if offline:
            raise DatasetError(
                f"{spec}: no such directory, and the hub dataset {repo!r}{where} is not in the "
                f"local Hugging Face cache ({cache_dir or 'the default cache'}); offline "
                f"(HF_HUB_OFFLINE), so it was not downloaded ({cached_err})") from cached_err
    log.info("downloading the hub dataset %s%s", repo, where)
    try:
        return Path(snapshot_download(repo, repo_type="dataset", revision=revision,
                                      cache_dir=cache_dir))
    except Exception as err:  # network errors, a missing repo or revision, no permission
        raise DatasetError(
            f"{spec}: no such directory, and the hub dataset {repo!r}{where} is neither in the "
            f"local Hugging Face cache ({cache_dir or 'the default cache'}) nor downloadable "
            f"({type(err).__name__}: {err}); fetch it where there is a network, or pass a "
            f"local directory") from err
