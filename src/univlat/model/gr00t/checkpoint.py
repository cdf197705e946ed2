"""One strict loader for a whole GR00T N1.7 checkpoint, and the writer of the same layout.

Reads `config.json` (the model is built from it, never from our defaults), the single or
sharded safetensors (with `model.safetensors.index.json`; LeRobot's `_groot_model.` key
prefix accepted), the three sidecars and the `model_name` directory. Rules:

- every tensor in the file is consumed, or on IGNORED with its reason (the tied LM head,
  which must equal the token embedding);
- every module upstream has is filled: a missing, extra or mis-shaped key is an error naming
  the key, the expected and the actual shape;
- only `tactile.*` and `tactile_aux.*` keep their initialisation (a univlat fine-tune carries
  them too, and they are loaded then);
- no lossy cast: a tensor keeps its stored dtype or is widened exactly (bf16 -> fp32); each
  loaded tensor is compared bitwise with the file in the wider dtype;
- the big modules are built on the meta device and the file's tensors are assigned as their
  parameters, so loading holds one copy of the weights (plus what widening adds).
"""

from __future__ import annotations

import json
import logging
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from univlat.config import PolicyConfig
from univlat.data.modality import SONIC_ACTION_GROUPS, SONIC_STATE_GROUPS
from univlat.data.normalize import Normalizer
from univlat.model import release_io
from univlat.model.action_head import FlowMatchingActionHead
from univlat.model.gr00t.images import ImageSettings
from univlat.model.gr00t.processor import (
    BUILTIN_EMBODIMENT_IDS,
    EMBODIMENT_IDS,
    PROCESSOR_CONFIG,
    STATISTICS,
    Gr00tProcessor,
    resolve_model_dir,
    statistics_from_stats,
    stats_from_statistics,
)
from univlat.model.gr00t.release import (
    DEFAULT_TAG,
    policy_config,
    read_release_config,
    release_config,
)
from univlat.model.policy import AUX_PREFIX, UniVLaTPolicy
from univlat.model.qwen3vl_backbone import (
    Qwen3VLBackbone,
    build_qwen3vl,
    rebuild_rope,
    resolve_dtype,
)
from univlat.model.release_io import (
    SHARD_BYTES,
    CheckpointLayoutError,
    LoadReport,
    StoredTensor,
    assign_module,
    check_layout,
    iter_tensors,
    no_meta,
    read_json,
    read_tensor,
    weight_files,
    write_weights,
)

log = logging.getLogger(__name__)
BACKBONE, HEAD, TACTILE = "backbone.model.", "action_head.", "tactile."
LM_HEAD = "backbone.model.lm_head.weight"
EMBED = "backbone.model.model.language_model.embed_tokens.weight"
WRAPPERS = ("_groot_model.",)  # LeRobot's GrootPolicy saves the model under this attribute
#: released tensors that may be left unused, and why
IGNORED = {LM_HEAD: "the unused LM head, tied to the token embedding (checked equal)"}
UNIVLAT_SECTION = "univlat"  # our PolicyConfig inside a fine-tune's config.json


@dataclass
class Gr00tAssets:
    """Everything beside the weights: config, sidecars, processor, normalisation."""

    path: Path
    release: dict[str, Any]
    processor_kwargs: dict[str, Any]
    statistics: dict[str, Any]
    embodiment_ids: dict[str, int]
    model_dir: Path
    tag: str
    processor: Gr00tProcessor | None = None

    @property
    def embodiment_id(self) -> int:
        return int(self.embodiment_ids[self.tag])

    def modality(self, kind: str) -> dict[str, Any]:
        return (self.processor_kwargs.get("modality_configs", {}).get(self.tag, {})
                .get(kind, {}))

    def groups(self, kind: str) -> list[tuple[str, int]]:
        """(group, dims) of `kind` (state | action) in modality-key order, sized from the
        statistics (the SONIC groups when the checkpoint has none for the tag)."""
        keys = self.modality(kind).get("modality_keys")
        stats = self.statistics.get(self.tag, {}).get(kind, {})
        if not keys or not stats:
            return list(SONIC_STATE_GROUPS if kind == "state" else SONIC_ACTION_GROUPS)
        return [(k, len(stats[k]["min"]) if k in stats else 0) for k in keys]

    def normalizer(self) -> Normalizer | None:
        """statistics.json for the tag as our normaliser (None when the tag has no stats)."""
        if self.tag not in self.statistics:
            return None
        mode = "quantile" if self.processor_kwargs.get("use_percentiles", True) else "min_max"
        stats = {k: stats_from_statistics(self.statistics, self.tag, k,
                                          [g for g, _ in self.groups(k)])
                 for k in ("state", "action")}
        for s in stats.values():
            s["count"] = [0]
        return Normalizer(stats, {"state": mode, "action": mode, "tactile": "identity"})


def read_assets(path: str | Path, tag: str = DEFAULT_TAG, download: bool = True,
                processor: bool = True) -> Gr00tAssets:
    path = Path(path)
    release = read_release_config(path)
    proc_cfg = read_json(path / PROCESSOR_CONFIG, "the processor's settings")
    kwargs = proc_cfg.get("processor_kwargs", proc_cfg)
    ids = {**BUILTIN_EMBODIMENT_IDS, **read_json(path / EMBODIMENT_IDS, "embodiment indices",
                                             required=False)}
    if tag not in ids:
        raise CheckpointLayoutError(f"{path / EMBODIMENT_IDS}: no embodiment {tag!r}; have "
                                    f"{sorted(ids)}")
    model_dir = resolve_model_dir(str(release.get("model_name", "")), path, download)
    assets = Gr00tAssets(path, release, kwargs, read_json(path / STATISTICS, "statistics",
                                                      required=False), ids, model_dir, tag)
    if processor:
        assets.processor = Gr00tProcessor.from_model_dir(
            model_dir, ImageSettings.from_processor_kwargs(kwargs),
            formalize=bool(kwargs.get("formalize_language", True)))
    return assets


# ------------------------------------------------------------------ tensors in the file
def read_headers(path: Path) -> dict[str, StoredTensor]:
    """Names (LeRobot's wrapper prefix removed), dtypes and shapes, from the headers only."""
    return release_io.read_headers(path, WRAPPERS)


def _dtype_for(backbone: torch.dtype, head: torch.dtype | None):
    return lambda name: backbone if name.startswith(BACKBONE) else head


@dataclass
class LoadPlan:
    """What loading a checkpoint into a variant means, decided from the headers alone."""

    assets: Gr00tAssets
    cfg: PolicyConfig
    stored: dict[str, StoredTensor]
    qwen: nn.Module  # on the meta device
    head: nn.Module  # on the meta device
    expected: dict[str, tuple[int, ...]]
    names: set[str]  # tensors to load
    new: list[str]  # our modules' tensors that keep their initialisation
    backbone_dtype: torch.dtype


def plan_load(path: str | Path, variant: str | None = None, *, tag: str = DEFAULT_TAG,
              inference_only: bool = False, device: str | torch.device = "cpu",
              backbone_dtype: str = "auto", state_dim: int | None = None,
              action_dim: int | None = None, overrides: dict[str, Any] | None = None,
              download: bool = True, processor: bool = True) -> LoadPlan:
    """Sidecars, config and headers read, modules built on the meta device, the layout
    checked (every rule but the bitwise one, which needs the data); nothing allocated.
    `variant` None: a univlat fine-tune's own variant, no_tactile for a release."""
    path = Path(path)
    assets = read_assets(path, tag, download, processor)
    own = assets.release.get(UNIVLAT_SECTION)
    if own is not None and variant in (None, own.get("variant")):
        cfg = PolicyConfig.from_dict(own)
    else:
        dims = {"state": state_dim, "action": action_dim}
        for kind in dims:
            if dims[kind] is None:
                dims[kind] = sum(d for _, d in assets.groups(kind))
        cfg = policy_config(assets.release, variant or "no_tactile",
                            embodiment_id=assets.embodiment_id, state_dim=dims["state"],
                            action_dim=dims["action"], **(overrides or {}))
    bdtype = resolve_dtype(cfg.backbone.dtype if backbone_dtype == "auto" else backbone_dtype,
                           device)
    with torch.device("meta"):
        qwen = build_qwen3vl(assets.model_dir, cfg.backbone.select_layer, bdtype)
        head = FlowMatchingActionHead(cfg.head)
        probe = UniVLaTPolicy(cfg, inference_only, backbone=_MetaBackbone(qwen),
                              action_head=head)
    expected = {f"{BACKBONE}{k}": tuple(v.shape) for k, v in qwen.state_dict().items()}
    expected.update({f"{HEAD}{k}": tuple(v.shape) for k, v in head.state_dict().items()})
    ours = {k: tuple(v.shape) for k, v in probe.state_dict().items()
            if k.startswith((TACTILE, AUX_PREFIX))}
    expected.update(ours)
    stored = {k: v for k, v in read_headers(path).items()
              if not (inference_only and k.startswith(AUX_PREFIX))}
    names = check_layout(expected, stored, path, IGNORED, (TACTILE, AUX_PREFIX), "GR00T N1.7")
    return LoadPlan(assets, cfg, stored, qwen, head, expected, names,
                    sorted(k for k in ours if k not in stored), bdtype)


def load_gr00t(path: str | Path, variant: str | None = None, *, tag: str = DEFAULT_TAG,
               inference_only: bool = False, device: str | torch.device = "cpu",
               backbone_dtype: str = "auto", head_dtype: torch.dtype | str | None = "auto",
               state_dim: int | None = None, action_dim: int | None = None,
               overrides: dict[str, Any] | None = None, download: bool = True
               ) -> tuple[UniVLaTPolicy, LoadReport, Gr00tAssets]:
    """The policy of `variant` on a GR00T N1.7 checkpoint (released, or a univlat fine-tune,
    whose own variant and tactile modules then load too). `head_dtype` "auto" gives fp32
    master weights for training and the backbone's dtype for inference; None keeps the
    file's dtype."""
    path, device = Path(path), torch.device(device)
    plan = plan_load(path, variant, tag=tag, inference_only=inference_only, device=device,
                     backbone_dtype=backbone_dtype, state_dim=state_dim, action_dim=action_dim,
                     overrides=overrides, download=download)
    assets, cfg, stored, names = plan.assets, plan.cfg, plan.stored, plan.names
    qwen, head, bdtype = plan.qwen, plan.head, plan.backbone_dtype
    if head_dtype == "auto":
        head_dtype = bdtype if inference_only else torch.float32
    report = LoadReport(file_bytes=sum(f.stat().st_size for f in weight_files(path)))
    report.ignored = {k: v for k, v in IGNORED.items() if k in stored}
    dtype_of = _dtype_for(bdtype, head_dtype)
    assign_module(qwen, BACKBONE, stored, {n for n in names if n.startswith(BACKBONE)}, report,
                  dtype_of, device, filled_later=(LM_HEAD,))
    if LM_HEAD in stored:  # optional; when present it must be the tied embedding
        lm = read_tensor(stored, LM_HEAD)
        embed = language_model_embed(qwen)
        if not torch.equal(lm.to(embed.dtype).cpu(), embed.detach().cpu()):
            raise CheckpointLayoutError(f"{LM_HEAD}: differs from {EMBED}; the release ties them")
    qwen.lm_head.weight = qwen.model.language_model.embed_tokens.weight
    rebuild_rope(qwen, device)
    assign_module(head, HEAD, stored, {n for n in names if n.startswith(HEAD)}, report,
                  dtype_of, device)
    no_meta(qwen, "backbone")
    no_meta(head, "action_head")
    policy = UniVLaTPolicy(cfg, inference_only,
                           backbone=Qwen3VLBackbone(cfg.backbone, qwen, assets.processor),
                           action_head=head)
    policy.to(device)  # the tactile pathway and the predictors, built on the CPU
    ours_stored = {n for n in names if n.startswith((TACTILE, AUX_PREFIX))}
    if ours_stored:
        state = dict(iter_tensors(stored, ours_stored))
        policy.load_state_dict(state, strict=False)
        report.loaded += sorted(state)
    report.new = list(plan.new)
    policy.gr00t = assets  # the sidecars a save in the released layout writes back
    policy._stored_dtypes = dict(report.stored_dtypes)
    log.info("GR00T N1.7 %s: %d tensors loaded (%d widened), %d ignored, %d new (%s)", path,
             len(report.loaded), report.widened, len(report.ignored), len(report.new),
             cfg.variant)
    return policy, report, assets


def language_model_embed(qwen: nn.Module) -> torch.Tensor:
    return qwen.model.language_model.embed_tokens.weight


class _MetaBackbone(nn.Module):
    """Stands in for the backbone while the policy's own modules are sized."""

    frozen_prefixes: tuple[str, ...] = ()
    input_keys = ("input_ids",)

    def __init__(self, qwen: nn.Module) -> None:
        super().__init__()
        self.visual_latent_dim = int(qwen.config.vision_config.out_hidden_size)


# ------------------------------------------------------------------ writing the same layout
def save_gr00t(out: str | Path, policy: UniVLaTPolicy, normalizer: Normalizer | None,
               inference_only: bool = False, shard_bytes: int = SHARD_BYTES) -> None:
    """A GR00T N1.7 directory of `policy` (which carries its base's assets): config.json (the
    base's fields, our modules' values, our PolicyConfig under "univlat"), the weights (the
    backbone in the dtype it was stored in, losslessly; our modules beside), the sidecars with
    our statistics for the tag. A no_tactile fine-tune holds exactly the released keys."""
    out = Path(out)
    assets: Gr00tAssets = policy.gr00t
    state = policy.checkpoint_state_dict(inference_only)
    state.pop(LM_HEAD, None)  # tied: saved once, as the embedding
    src = getattr(policy, "_stored_dtypes", {})
    tensors = {}
    for k, v in state.items():
        v = v.detach()
        if k.startswith(BACKBONE) and not v.requires_grad and k in src:
            v = v.to(getattr(torch, src[k]))  # frozen, widened from this dtype: exact
        tensors[k] = v.cpu()
    write_weights(out, tensors, shard_bytes)
    cfg = release_config(policy.cfg, assets.release)
    cfg[UNIVLAT_SECTION] = policy.cfg.to_dict()
    model_name = cfg.get("model_name", "")
    local = assets.path / model_name
    if model_name and not Path(model_name).is_absolute() and (local / "config.json").is_file():
        shutil.copytree(local, out / model_name, dirs_exist_ok=True)  # a relative model dir
    (out / "config.json").write_text(json.dumps(cfg, indent=2))
    kwargs = dict(assets.processor_kwargs)
    (out / PROCESSOR_CONFIG).write_text(json.dumps(
        {"processor_class": "Gr00tN1d7Processor", "processor_kwargs": kwargs}, indent=2))
    statistics = dict(assets.statistics)
    if normalizer is not None and {"state", "action"} <= set(normalizer.stats):
        statistics[assets.tag] = {
            "state": statistics_from_stats(normalizer.stats["state"], assets.groups("state")),
            "action": statistics_from_stats(normalizer.stats["action"],
                                            assets.groups("action"))}
    (out / STATISTICS).write_text(json.dumps(statistics))
    (out / EMBODIMENT_IDS).write_text(json.dumps(assets.embodiment_ids, indent=2))
