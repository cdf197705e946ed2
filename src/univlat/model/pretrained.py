"""Load a released Isaac-GR00T action head (N1.6 / N1.7 layout) into a Uni-VLaT policy.

Our action-head modules carry GR00T's names and shapes, so the map is the identity on
`action_head.*`; the tactile pathway (`tactile.*`) and the predictive modules (`tactile_aux.*`)
are new and keep their initialisation. Every copied tensor is checked bitwise afterwards.
Backbone (VLM) weights are not touched here: they belong to the backbone loader.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import torch
from safetensors import safe_open

from univlat.model.policy import UniVLaTPolicy

log = logging.getLogger(__name__)
HEAD_PREFIX = "action_head."
#: prefixes other tools add in front of GR00T's own names (LeRobot's GrootPolicy)
KNOWN_WRAPPERS = ("_groot_model.",)


@dataclass
class HeadLoadReport:
    loaded: list[str] = field(default_factory=list)
    new_in_policy: list[str] = field(default_factory=list)  # ours, absent from the release
    unused_in_checkpoint: list[str] = field(default_factory=list)


def _weight_files(path: Path) -> list[Path]:
    if path.is_file():
        return [path]
    index = path / "model.safetensors.index.json"
    if index.is_file():
        names = sorted(set(json.loads(index.read_text())["weight_map"].values()))
        return [path / n for n in names]
    single = path / "model.safetensors"
    if single.is_file():
        return [single]
    raise FileNotFoundError(f"{path}: no model.safetensors or model.safetensors.index.json")


def load_gr00t_action_head(policy: UniVLaTPolicy, checkpoint: str | Path) -> HeadLoadReport:
    """Copy `action_head.*` tensors of a released checkpoint into `policy`; shapes must match."""
    ours = {k: v for k, v in policy.state_dict().items() if k.startswith(HEAD_PREFIX)}
    found: dict[str, torch.Tensor] = {}
    for f in _weight_files(Path(checkpoint)):
        with safe_open(str(f), framework="pt") as fh:
            for key in fh.keys():  # noqa: SIM118 - safe_open has no __iter__
                name = key
                for wrapper in KNOWN_WRAPPERS:
                    name = name.removeprefix(wrapper)
                if name.startswith(HEAD_PREFIX):
                    found[name] = fh.get_tensor(key)
    if not found:
        raise ValueError(f"{checkpoint}: no '{HEAD_PREFIX}*' tensors; is this a GR00T checkpoint?")
    report = HeadLoadReport()
    with torch.no_grad():
        for name, tensor in sorted(found.items()):
            if name not in ours:
                report.unused_in_checkpoint.append(name)
                continue
            if tuple(tensor.shape) != tuple(ours[name].shape):
                raise ValueError(f"{name}: checkpoint shape {tuple(tensor.shape)}, policy expects "
                                 f"{tuple(ours[name].shape)}; build the policy from the "
                                 "checkpoint's config.json values (e.g. head.num_layers)")
            ours[name].copy_(tensor.to(ours[name].dtype))
            report.loaded.append(name)
    report.new_in_policy = sorted(set(ours) - set(found))
    for name in report.loaded:  # bitwise: every released tensor arrived unchanged
        if not torch.equal(ours[name], found[name].to(ours[name].dtype)):
            raise RuntimeError(f"{name}: copied tensor differs from the checkpoint")
    policy.reset_teachers()  # the proprio teacher must start from the released state encoder
    log.info("GR00T head: %d tensors loaded, %d new in policy, %d unused in checkpoint",
             len(report.loaded), len(report.new_in_policy), len(report.unused_in_checkpoint))
    return report
