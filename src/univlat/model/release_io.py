"""What every strict loader of a released checkpoint shares (GR00T N1.7, pi0.5).

- the headers are read first (names, dtypes, shapes, without the data), with a release's
  wrapper prefixes removed and its names mapped onto our module names;
- the layout is checked against the model built on the meta device: every tensor in the file
  is used or on the loader's short ignore list (with its reason); a missing, extra or
  mis-shaped key is an error naming the key (as the file spells it), the expected and the
  actual;
- tensors are assigned as the module's parameters (one copy of the weights), keeping their
  stored dtype or widened exactly (bf16 -> fp32, compared bitwise); a lossy cast is refused;
- written back as safetensors shards with transformers' index.
"""

from __future__ import annotations

import contextlib
import json
import math
import shutil
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import torch
from safetensors import safe_open
from torch import nn

INDEX = "model.safetensors.index.json"
SHARD_BYTES = 4 * 2**30


class CheckpointLayoutError(ValueError):
    """The checkpoint does not have the released layout; the message names the key."""


@dataclass
class StoredTensor:
    file: Path
    key: str  # as stored (wrapper prefix included)
    dtype: torch.dtype
    shape: tuple[int, ...]


@dataclass
class LoadReport:
    loaded: list[str] = field(default_factory=list)
    ignored: dict[str, str] = field(default_factory=dict)
    new: list[str] = field(default_factory=list)  # ours, keeping their initialisation
    widened: int = 0  # tensors cast bf16 -> fp32 (exactly)
    file_bytes: int = 0
    stored_dtypes: dict[str, str] = field(default_factory=dict)  # name -> dtype in the file


def read_json(path: Path, what: str, required: bool = True) -> dict:
    if not path.is_file():
        if required:
            raise CheckpointLayoutError(f"{path}: missing ({what})")
        return {}
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise CheckpointLayoutError(f"{path}: not valid JSON ({err})") from err


def weight_files(path: Path) -> list[Path]:
    index = path / INDEX
    if index.is_file():
        files = sorted(set(read_json(index, "the shard index")["weight_map"].values()))
        missing = [f for f in files if not (path / f).is_file()]
        if missing:
            raise CheckpointLayoutError(f"{path}: shards {missing} named in {INDEX} are missing")
        return [path / f for f in files]
    if (path / "model.safetensors").is_file():
        return [path / "model.safetensors"]
    raise CheckpointLayoutError(f"{path}: no model.safetensors or {INDEX}")


_DTYPES = {"BF16": torch.bfloat16, "F16": torch.float16, "F32": torch.float32,
           "F64": torch.float64, "I64": torch.int64, "I32": torch.int32, "U8": torch.uint8,
           "BOOL": torch.bool}


def read_headers(path: Path, wrappers: tuple[str, ...] = (),
                 rename: Callable[[str], str] | None = None) -> dict[str, StoredTensor]:
    """Our names -> where each tensor is stored, from the headers only. `wrappers` are
    prefixes a release may add (removed); `rename` maps the release's names onto ours."""
    out: dict[str, StoredTensor] = {}
    for f in weight_files(path):
        with safe_open(str(f), framework="pt") as fh:
            for key in fh.keys():  # noqa: SIM118 - safe_open has no __iter__
                name = key
                for wrapper in wrappers:
                    name = name.removeprefix(wrapper)
                if rename is not None:
                    name = rename(name)
                if name in out:
                    raise CheckpointLayoutError(f"{path}: tensor {key!r} stored twice "
                                                f"({out[name].key} in {out[name].file.name}, "
                                                f"{key} in {f.name})")
                sl = fh.get_slice(key)
                out[name] = StoredTensor(f, key, _DTYPES[sl.get_dtype()], tuple(sl.get_shape()))
    return out


def iter_tensors(stored: dict[str, StoredTensor], names: set[str]
                 ) -> Iterator[tuple[str, torch.Tensor]]:
    by_file: dict[Path, list[str]] = {}
    for n in sorted(names):
        by_file.setdefault(stored[n].file, []).append(n)
    for f, ns in by_file.items():
        with safe_open(str(f), framework="pt") as fh:
            for n in ns:
                yield n, fh.get_tensor(stored[n].key)


def read_tensor(stored: dict[str, StoredTensor], name: str) -> torch.Tensor:
    return next(iter_tensors(stored, {name}))[1]


def exact_dtype(name: str, stored: torch.dtype, want: torch.dtype | None) -> torch.dtype:
    """The dtype to load `name` as: `want`, if that is the stored one or exactly wider."""
    want = want or stored
    if stored == want or not stored.is_floating_point:
        return stored
    if torch.finfo(want).bits > torch.finfo(stored).bits:
        return want  # widening is exact
    raise CheckpointLayoutError(f"{name}: stored as {stored}, the model wants {want}: a lossy "
                                "cast; load with a dtype at least as wide as the file's")


def check_layout(expected: dict[str, tuple[int, ...]], stored: dict[str, StoredTensor],
                 path: Path, ignored: dict[str, str], optional: tuple[str, ...], what: str,
                 file_name: Callable[[str], str] | None = None) -> set[str]:
    """The names to load; raises for any missing, extra or mis-shaped key, named as in the
    file (`file_name`: ours -> the release's, where they differ). `optional`: prefixes of our
    modules, which keep their initialisation when the file lacks them."""
    unexpected = sorted(stored[k].key for k in set(stored) - set(expected) - set(ignored))
    if unexpected:
        raise CheckpointLayoutError(
            f"{path}: {len(unexpected)} tensor(s) the model does not have, e.g. "
            f"{unexpected[:6]}; is this a {what} checkpoint of this config.json?")
    missing = sorted((file_name or str)(k) for k in set(expected) - set(stored)
                     if k not in ignored and not k.startswith(optional))
    if missing:
        raise CheckpointLayoutError(f"{path}: {len(missing)} tensor(s) missing from the file, "
                                    f"e.g. {missing[:6]}")
    for name in sorted(set(stored) & set(expected)):
        if stored[name].shape != expected[name]:
            raise CheckpointLayoutError(f"{stored[name].key}: the file has shape "
                                        f"{stored[name].shape}, config.json gives "
                                        f"{expected[name]}")
    return {k for k in stored if k in expected and k not in ignored}


def assign_module(module: nn.Module, prefix: str, stored: dict[str, StoredTensor],
                  names: set[str], report: LoadReport, dtype_of: Callable[[str], torch.dtype |
                                                                          None],
                  device: torch.device, filled_later: tuple[str, ...] = ()) -> None:
    """Assign the file's tensors as `module`'s parameters (strict), each checked bitwise
    after widening. `filled_later`: our names that are tied afterwards (e.g. an LM head)."""
    state: dict[str, torch.Tensor] = {}
    for name, t in iter_tensors(stored, names):
        want = exact_dtype(stored[name].key, t.dtype, dtype_of(name))
        v = t.to(device=device, dtype=want)
        if want != t.dtype:
            report.widened += 1
            if not torch.equal(v.to(t.dtype).cpu(), t):
                raise CheckpointLayoutError(f"{stored[name].key}: widening {t.dtype} -> {want} "
                                            "changed it")
        state[name.removeprefix(prefix)] = v
        report.loaded.append(name)
        report.stored_dtypes[name] = str(t.dtype).removeprefix("torch.")
    result = module.load_state_dict(state, strict=False, assign=True)
    missing = [k for k in result.missing_keys if f"{prefix}{k}" not in filled_later]
    if missing or result.unexpected_keys:  # checked before; a bug if reached
        raise CheckpointLayoutError(f"{prefix}: missing {missing[:8]}, unexpected "
                                    f"{result.unexpected_keys[:8]}")


def no_meta(module: nn.Module, what: str) -> None:
    left = [n for n, t in [*module.named_parameters(), *module.named_buffers()] if t.is_meta]
    if left:
        raise CheckpointLayoutError(f"{what}: {len(left)} tensor(s) never filled, e.g. {left[:4]}")


def write_weights(out: Path, tensors: dict[str, torch.Tensor], shard_bytes: int = SHARD_BYTES
                  ) -> list[Path]:
    """safetensors shards of at most `shard_bytes`, named as transformers names them, with the
    weight-map index when there are several; returns the files."""
    from safetensors.torch import save_file

    names = sorted(tensors)
    shards, cur, size = [], [], 0
    for n in names:
        b = tensors[n].numel() * tensors[n].element_size()
        if cur and size + b > shard_bytes:
            shards.append(cur)
            cur, size = [], 0
        cur.append(n)
        size += b
    shards.append(cur)
    weight_map, files, seen = {}, [], set()
    for i, part in enumerate(shards):
        # tied tensors (an LM head sharing the embedding) are stored as two, as released
        own = {}
        for n in part:
            t = tensors[n].contiguous()
            ptr = t.untyped_storage().data_ptr()
            own[n] = t.clone() if ptr in seen else t
            seen.add(ptr)
        fname = (f"model-{i + 1:05d}-of-{len(shards):05d}.safetensors" if len(shards) > 1
                 else "model.safetensors")
        save_file(own, str(out / fname),
                  metadata={"format": "pt"})
        weight_map.update(dict.fromkeys(part, fname))
        files.append(out / fname)
    if len(shards) > 1:
        total = sum(t.numel() * t.element_size() for t in tensors.values())
        (out / INDEX).write_text(json.dumps({"metadata": {"total_size": total},
                                             "weight_map": weight_map}, indent=2))
    return files


def seeded_weights(shapes: dict[str, tuple[int, ...]], seed: int,
                   is_norm: Callable[[str, tuple[int, ...]], bool]) -> dict[str, torch.Tensor]:
    """Random fp32 weights drawn from one seeded CPU generator in sorted-name order, so they
    depend on the shapes alone (not on a library's initialisers): N(0, 0.02^2), and
    1 + N(0, 0.1^2) for what `is_norm` names (norm scales)."""
    g = torch.Generator().manual_seed(seed)
    out = {}
    for name in sorted(shapes):
        t = torch.randn(shapes[name], generator=g) * 0.02
        out[name] = 1.0 + 5.0 * t if is_norm(name, shapes[name]) else t
    return out


@contextlib.contextmanager
def building_dir(out: Path) -> Iterator[Path]:
    """A directory written under a temporary name and renamed into place when complete, so a
    failed write never leaves a half checkpoint; refuses to overwrite."""
    if out.exists():
        raise FileExistsError(f"{out}: already exists; refusing to overwrite")
    tmp = out.parent / f".tmp-{out.name}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        yield tmp
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def parameters_by_module(stored: dict[str, StoredTensor], modules: dict[str, str]
                         ) -> tuple[dict[str, int], dict[str, int]]:
    """Parameter counts per module group (the longest matching name prefix of `modules`
    names the group; 'other' when none) and tensor counts per stored dtype."""
    params: dict[str, int] = {}
    dtypes: dict[str, int] = {}
    for name, t in stored.items():
        group = module_of(name, modules)
        params[group] = params.get(group, 0) + math.prod(t.shape)
        dt = str(t.dtype).removeprefix("torch.")
        dtypes[dt] = dtypes.get(dt, 0) + 1
    return dict(sorted(params.items())), dtypes


def module_of(name: str, modules: dict[str, str]) -> str:
    best = max((p for p in modules if name.startswith(p)), key=len, default=None)
    return modules[best] if best else "other"


def load_outcome_lines(load: dict, interface: str) -> list[str]:
    """`inspect`'s account of loading as a variant: loaded, ignored with reasons, new by module,
    or why it would fail. `interface`: what the variant is loaded with (widths, embodiment)."""
    if not load["ok"]:
        return [f"  loading as {load['variant']} would FAIL: {load['error']}"]
    lines = [f"  loading as {load['variant']} ({interface}): {load['loaded']} tensors loaded"]
    lines += [f"    ignored {k}: {why}" for k, why in load["ignored"].items()]
    lines += [f"    new, initialised: {n} tensors of the {mod}" for mod, n in load["new"].items()]
    return lines
