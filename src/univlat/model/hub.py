"""Local directories or hub ids, resolved without surprises.

A released checkpoint names companions by hub id (GR00T N1.7 its Qwen3-VL config and
tokenizer, pi0.5 the PaliGemma tokenizer). They are taken from a local directory (relative to
the checkpoint first), else from the local Hugging Face cache, else downloaded when a network
is there; otherwise the error says what to download.
"""

from __future__ import annotations

from pathlib import Path

#: what a companion needs: configs, tokenizers, templates (weights come with the checkpoint)
COMPANION_PATTERNS = ["*.json", "*.jinja", "*.txt", "*.model", "tokenizer*"]


class ModelNotFoundError(FileNotFoundError):
    """A companion is neither a local directory nor in the local Hugging Face cache."""


def resolve_companion(name: str, key: str, marker: str, base_dir: str | Path | None = None,
                      download: bool = True) -> Path:
    """`name` (a path, or a hub id) -> a local directory holding `marker`.

    `key` names the setting in errors (e.g. `model_name`); `marker` is the file that makes a
    directory the right one (e.g. `config.json`)."""
    for base in ([Path(base_dir)] if base_dir else []) + [Path.cwd()]:
        cand = Path(name) if Path(name).is_absolute() else base / name
        if (cand / marker).is_file():
            return cand
    if Path(name).exists():
        raise ModelNotFoundError(f"{key} {name!r}: {name}/{marker} missing")
    try:
        from huggingface_hub import snapshot_download
    except ImportError as err:
        raise ModelNotFoundError(f"{key} {name!r}: not a local directory, and "
                                 "huggingface_hub is not installed") from err
    try:
        return Path(snapshot_download(name, allow_patterns=COMPANION_PATTERNS,
                                      local_files_only=True))
    except Exception:
        if not download:
            raise ModelNotFoundError(_missing_message(name, key)) from None
    try:
        return Path(snapshot_download(name, allow_patterns=COMPANION_PATTERNS))
    except Exception as err:
        raise ModelNotFoundError(_missing_message(name, key) + f" ({err})") from err


def _missing_message(name: str, key: str) -> str:
    return (f"{key} {name!r}: not a local directory and not in the local Hugging Face cache, "
            f"and it could not be downloaded. Download it where a network is (huggingface_hub's "
            f"CLI: `hf download {name} --exclude '*.safetensors'`; gated models need their "
            f"licence accepted on the hub first), or point {key} at a local copy")
