"""One strict loader for a whole pi0.5 checkpoint (LeRobot's `pi05_base` layout, openpi's
PyTorch conversion, a univlat fine-tune), and the writer of the same layout.

The rules are the GR00T loader's (`univlat.model.release_io`). What is pi0.5's own:

- names: the file's `paligemma_with_expert.paligemma.*` is our `backbone.paligemma.*`,
  `paligemma_with_expert.gemma_expert.*` and `action_in_proj`, `action_out_proj`,
  `time_mlp_in`, `time_mlp_out` are under our `action_expert.`; LeRobot's `model.` prefix is
  accepted; the vision tower's `vision_model.` level (what openpi writes) maps onto whatever the
  installed transformers nests;
- the token embedding: from `...embed_tokens.weight`, or (openpi, whose file keeps only one
  name of a tied pair) from the LM head; an LM head beside the embedding is unused (checked
  equal when tied);
- ignored, with reasons: the VLM's LM head, the expert's LM head (random in openpi's file),
  plain norm weights of the expert (its norms are adaptive);
- re-initialised, with reasons: `action_in_proj` / `action_out_proj` when the action width
  differs from the release's (the G1's 64-dim SONIC tokens against pi0.5's 32); the horizon
  needs nothing (the expert's positions are rotary);
- new: `tactile.*` (the tactile pathway and the proprio token's encoder) and `tactile_aux.*`.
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

from univlat.config import PolicyConfig, with_overrides
from univlat.data.normalize import Normalizer
from univlat.model.hub import resolve_companion
from univlat.model.pi05.paligemma import PaliGemmaBackbone, build_paligemma, vision_prefix
from univlat.model.pi05.policy import Pi05ActionExpert, Pi05Policy
from univlat.model.pi05.processor import Pi05Processor, load_tokenizer
from univlat.model.pi05.release import (
    UNIVLAT_SECTION,
    Pi05Release,
    image_feature_keys,
    policy_config,
    read_release,
    release_config,
)
from univlat.model.policy import AUX_PREFIX
from univlat.model.qwen3vl_backbone import rebuild_rope, resolve_dtype
from univlat.model.release_io import (
    SHARD_BYTES,
    LoadReport,
    StoredTensor,
    assign_module,
    check_layout,
    iter_tensors,
    no_meta,
    read_headers,
    read_json,
    read_tensor,
    weight_files,
    write_weights,
)

log = logging.getLogger(__name__)
BACKBONE, EXPERT, TACTILE = "backbone.", "action_expert.", "tactile."
VLM = "backbone.paligemma."
EMBED = "backbone.paligemma.model.language_model.embed_tokens.weight"
LM_HEAD = "backbone.paligemma.lm_head.weight"
EXPERT_LM_HEAD = "action_expert.gemma_expert.lm_head.weight"
ACTION_PROJ = tuple(f"action_expert.{m}.{p}" for m in ("action_in_proj", "action_out_proj")
                    for p in ("weight", "bias"))
WRAPPERS = ("model.",)  # LeRobot's PI05Policy keeps the model under `model`
TOKENIZER_DIR = "tokenizer"  # our checkpoints keep the PaliGemma tokenizer beside the weights
NORMALIZATION = "normalization.json"
#: file -> our names (the first match wins); the reverse is used to write
_RENAMES = (("paligemma_with_expert.paligemma.", VLM),
            ("paligemma_with_expert.gemma_expert.", "action_expert.gemma_expert."),
            ("action_in_proj.", "action_expert.action_in_proj."),
            ("action_out_proj.", "action_expert.action_out_proj."),
            ("time_mlp_in.", "action_expert.time_mlp_in."),
            ("time_mlp_out.", "action_expert.time_mlp_out."))
_FILE_VISION = "backbone.paligemma.model.vision_tower.vision_model."


def _expert_plain_norm(name: str) -> bool:
    return name.startswith("action_expert.gemma_expert.model.") and (
        name.endswith(("input_layernorm.weight", "post_attention_layernorm.weight"))
        or name == "action_expert.gemma_expert.model.norm.weight")


def ignored_reason(name: str) -> str | None:
    """Why a released tensor is left unused (None: it is not on the list)."""
    if name == LM_HEAD:
        return "the VLM's LM head: pi0.5 never decodes text (checked equal when tied)"
    if name == EXPERT_LM_HEAD:
        return "the action expert's LM head: never used (openpi's conversion leaves it random)"
    if name == "action_expert.gemma_expert.model.embed_tokens.weight":
        return "the action expert's token embedding: never used"
    if _expert_plain_norm(name):
        return "a plain norm weight of the action expert, whose norms are adaptive (adaRMS)"
    return None


def renamer(vision: str):
    """The file's names -> ours, for a model whose SigLIP modules sit at `vision`."""
    ours_vision = "backbone.paligemma.model.vision_tower." + vision

    def rename(name: str) -> str:
        for src, dst in _RENAMES:
            if name.startswith(src):
                name = dst + name[len(src):]
                break
        if name.startswith(_FILE_VISION):
            name = ours_vision + name[len(_FILE_VISION):]
        return name

    return rename


def file_name(name: str, vision: str) -> str:
    """Ours -> the release's name (openpi's, with `vision_model.`)."""
    ours_vision = "backbone.paligemma.model.vision_tower." + vision
    if name.startswith(ours_vision):
        name = _FILE_VISION + name[len(ours_vision):]
    for src, dst in _RENAMES:
        if name.startswith(dst):
            return src + name[len(dst):]
    return name


@dataclass
class Pi05Assets:
    """Everything beside the weights, kept on the policy for saving."""

    path: Path
    release: Pi05Release
    tokenizer_dir: Path
    normalizer: Normalizer | None

    @property
    def views(self) -> tuple[str, ...] | None:
        """The camera names the policy reads, in order: a fine-tune's own, else the release's
        image features (`observation.images.<name>`)."""
        own = self.release.config.get(UNIVLAT_SECTION, {}).get("views")
        if own:
            return tuple(own)
        keys = image_feature_keys(self.release)
        return tuple(k.rsplit(".", 1)[-1] for k in keys) or None


def resolve_tokenizer(path: Path, release: Pi05Release, cfg_name: str,
                      tokenizer: str | None, download: bool) -> Path:
    """The PaliGemma tokenizer: `tokenizer` if given, else the checkpoint's own `tokenizer/`,
    else its `univlat.tokenizer`, else `cfg_name` (google/paligemma-3b-pt-224) from the cache."""
    if tokenizer is None and (path / TOKENIZER_DIR / "tokenizer_config.json").is_file():
        return path / TOKENIZER_DIR
    name = tokenizer or release.config.get("univlat", {}).get("tokenizer") or cfg_name
    return resolve_companion(name, "the PaliGemma tokenizer", "tokenizer_config.json", path,
                             download)


def release_normalizer(path: Path) -> Normalizer | None:
    """The checkpoint's normalisation: ours (normalization.json), else LeRobot's normalizer
    step (policy_preprocessor.json), else openpi's assets/*/norm_stats.json; pi0.5's
    unclipped quantile mapping."""
    if (path / NORMALIZATION).is_file():
        return Normalizer.load(path / NORMALIZATION)
    stats: dict[str, dict[str, list[float]]] = {}
    pre = read_json(path / "policy_preprocessor.json", "LeRobot's preprocessor", False)
    for step in pre.get("steps", []):
        state_file = step.get("state_file")
        if state_file and "normalizer" in str(step.get("registry_name", state_file)):
            from safetensors.torch import load_file

            flat = load_file(str(path / state_file))
            for ours, theirs in (("state", "observation.state"), ("action", "action")):
                found = {s: flat[f"{theirs}.{s}"].double().tolist()
                         for s in ("q01", "q99", "mean", "std", "min", "max")
                         if f"{theirs}.{s}" in flat}
                if {"q01", "q99"} <= set(found):
                    stats[ours] = found
    if not stats:
        for f in sorted(path.glob("assets/**/norm_stats.json")):
            norm = read_json(f, "openpi's normalisation").get("norm_stats", {})
            for ours, theirs in (("state", "state"), ("action", "actions")):
                if theirs in norm and {"q01", "q99"} <= set(norm[theirs]):
                    stats[ours] = {k: list(v) for k, v in norm[theirs].items()}
            break
    if {"state", "action"} - set(stats):
        return None
    return Normalizer(stats, {"state": "quantile_unclipped", "action": "quantile_unclipped",
                              "tactile": "identity"})


@dataclass
class LoadPlan:
    """What loading a checkpoint into a variant means, decided from the headers alone."""

    release: Pi05Release
    cfg: PolicyConfig
    stored: dict[str, StoredTensor]
    paligemma: nn.Module  # on the meta device
    expert: nn.Module  # on the meta device
    expected: dict[str, tuple[int, ...]]
    names: set[str]  # tensors to load
    new: list[str]  # ours and the re-initialised: keep their initialisation
    ignored: dict[str, str]  # the file's names -> reason
    backbone_dtype: torch.dtype
    vision: str


def plan_load(path: str | Path, variant: str | None = None, *,
              inference_only: bool = False, device: str | torch.device = "cpu",
              backbone_dtype: str = "auto", state_dim: int | None = None,
              action_dim: int | None = None, horizon: int | None = None,
              overrides: dict[str, Any] | None = None) -> LoadPlan:
    """Config and headers read, modules built on the meta device, the layout checked (every
    rule but the bitwise one); nothing allocated. `variant` None: a univlat fine-tune's own
    variant, no_tactile (pi0.5 as released) for a release."""
    path = Path(path)
    release = read_release(path)
    own = release.own
    if own is not None and variant in (None, own.get("variant")):
        cfg = with_overrides(PolicyConfig.from_dict(own), overrides or {})
    else:
        cfg = policy_config(release, variant or "no_tactile", state_dim=state_dim,
                            action_dim=action_dim, horizon=horizon, **(overrides or {}))
    bdtype = resolve_dtype(cfg.backbone.dtype if backbone_dtype == "auto" else backbone_dtype,
                           device)
    with torch.device("meta"):
        paligemma = build_paligemma(cfg.pi05, bdtype)
        expert = Pi05ActionExpert(cfg)
        probe = Pi05Policy(cfg, PaliGemmaBackbone(cfg.backbone, cfg.pi05, paligemma),
                           inference_only, action_expert=expert)
    vision = vision_prefix(paligemma)
    expected = {k: tuple(v.shape) for k, v in probe.state_dict().items()}
    stored = {k: v for k, v in read_headers(path, WRAPPERS, renamer(vision)).items()
              if not (inference_only and k.startswith(AUX_PREFIX))}
    if EMBED not in stored and LM_HEAD in stored:  # openpi: the tied pair under one name
        stored[EMBED] = stored.pop(LM_HEAD)
    ignored = {n: r for n in stored
               if (r := ignored_reason(n)) is not None and (n not in expected or n == LM_HEAD)}
    replaced: dict[str, str] = {}  # the file's names -> why a fresh tensor replaces it
    new = []
    released_width = int(release.fields["max_action_dim"])
    if cfg.head.max_action_dim != released_width and own is None:
        for name in ACTION_PROJ:
            if name in stored:
                replaced[stored.pop(name).key] = (
                    f"re-initialised: the action width is {cfg.head.max_action_dim}, the "
                    f"release's {released_width}")
            new.append(name)
    excused = {**ignored, LM_HEAD: "tied to the token embedding"}
    names = check_layout(expected, stored, path, excused, (TACTILE, AUX_PREFIX, *ACTION_PROJ),
                         "pi0.5", file_name=lambda n: file_name(n, vision))
    new += sorted(k for k in expected if k.startswith((TACTILE, AUX_PREFIX)) and k not in stored)
    report_ignored = {stored[k].key: v for k, v in ignored.items()}
    report_ignored.update(replaced)
    return LoadPlan(release, cfg, stored, paligemma, expert, expected, names, new,
                    report_ignored, bdtype, vision)


def load_pi05(path: str | Path, variant: str | None = None, *, inference_only: bool = False,
              device: str | torch.device = "cpu", backbone_dtype: str = "auto",
              expert_dtype: torch.dtype | str | None = "auto", state_dim: int | None = None,
              action_dim: int | None = None, horizon: int | None = None,
              overrides: dict[str, Any] | None = None, tokenizer: str | None = None,
              download: bool = True) -> tuple[Pi05Policy, LoadReport, Pi05Assets]:
    """The policy of `variant` on a pi0.5 checkpoint. `expert_dtype` "auto": fp32 master
    weights for training, the VLM's dtype for inference; None keeps the file's."""
    path, device = Path(path), torch.device(device)
    plan = plan_load(path, variant, inference_only=inference_only, device=device,
                     backbone_dtype=backbone_dtype, state_dim=state_dim, action_dim=action_dim,
                     horizon=horizon, overrides=overrides)
    cfg, stored, names, bdtype = plan.cfg, plan.stored, plan.names, plan.backbone_dtype
    if expert_dtype == "auto":
        expert_dtype = bdtype if inference_only else torch.float32
    report = LoadReport(file_bytes=sum(f.stat().st_size for f in weight_files(path)),
                        ignored=dict(plan.ignored))
    tok_dir = resolve_tokenizer(path, plan.release, cfg.pi05.tokenizer, tokenizer, download)

    def dtype_of(name: str) -> torch.dtype | None:
        return bdtype if name.startswith(BACKBONE) else expert_dtype

    vlm_names = {n for n in names if n.startswith(VLM)}
    assign_module(plan.paligemma, VLM, stored, vlm_names, report, dtype_of, device,
                  filled_later=(LM_HEAD,))
    if LM_HEAD in stored:  # beside the embedding: tied (equal) or an unused untied head
        lm = read_tensor(stored, LM_HEAD)
        emb = plan.paligemma.model.language_model.embed_tokens.weight
        if not torch.equal(lm.to(emb.dtype).cpu(), emb.detach().cpu()):
            report.ignored[stored[LM_HEAD].key] += "; untied in this file, and unused"
    plan.paligemma.lm_head.weight = plan.paligemma.model.language_model.embed_tokens.weight
    rebuild_buffers(plan.paligemma, device)
    expert_names = {n for n in names if n.startswith(EXPERT)}
    new_expert = [n for n in plan.new if n.startswith(EXPERT)]
    if new_expert:  # the re-initialised action projections, as nn.Linear initialises them
        W, Da = cfg.pi05.expert.width, cfg.head.max_action_dim
        fresh = {"action_in_proj": nn.Linear(Da, W), "action_out_proj": nn.Linear(W, Da)}
        dtype = expert_dtype or torch.float32
        plan.expert.load_state_dict(
            {f"{m}.{k}": v.to(device, dtype) for m, lin in fresh.items()
             for k, v in lin.state_dict().items()}, strict=False, assign=True)
    assign_module(plan.expert, EXPERT, stored, expert_names, report, dtype_of, device,
                  filled_later=tuple(new_expert))
    no_meta(plan.paligemma, "backbone")
    no_meta(plan.expert, "action_expert")
    processor = Pi05Processor(load_tokenizer(tok_dir), cfg.pi05.max_token_len,
                              cfg.pi05.vision.image_size, cfg.pi05.discrete_state_input,
                              cfg.pi05.empty_cameras)
    backbone = PaliGemmaBackbone(cfg.backbone, cfg.pi05, plan.paligemma, processor)
    policy = Pi05Policy(cfg, backbone, inference_only, action_expert=plan.expert)
    policy.to(device)
    ours = {n for n in names if n.startswith((TACTILE, AUX_PREFIX))}
    if ours:
        state = dict(iter_tensors(stored, ours))
        policy.load_state_dict(state, strict=False)
        report.loaded += sorted(state)
    if plan.release.own is None:
        policy.reset_teachers()  # the EMA teachers start as copies of their online encoders
    report.new = list(plan.new)
    assets = Pi05Assets(path, plan.release, tok_dir, release_normalizer(path))
    policy.pi05_assets = assets
    policy.camera_views = assets.views
    policy._stored_dtypes = dict(report.stored_dtypes)
    log.info("pi0.5 %s (%s layout): %d tensors loaded (%d widened), %d ignored, %d new (%s)",
             path, plan.release.layout, len(report.loaded), report.widened,
             len(report.ignored), len(report.new), cfg.variant)
    return policy, report, assets


def rebuild_buffers(model: nn.Module, device: torch.device) -> None:
    """Non-persistent buffers are never in a file: after a meta-device build (or `to_empty`),
    rebuild the rotary tables from the config, Gemma's embedding scale and SigLIP's position
    ids."""
    rebuild_rope(model, device)
    for module in model.modules():
        if hasattr(module, "scalar_embed_scale"):
            module.register_buffer("embed_scale", torch.tensor(
                float(module.scalar_embed_scale), device=device), persistent=False)
        ids = getattr(module, "position_ids", None)
        if isinstance(ids, torch.Tensor):  # meta, or uninitialised after `to_empty`
            module.register_buffer("position_ids", torch.arange(
                ids.shape[-1], device=device).expand(1, -1), persistent=False)


# ------------------------------------------------------------------ writing the same layout
def save_pi05(out: str | Path, policy: Pi05Policy, normalizer: Normalizer | None,
              inference_only: bool = False, shard_bytes: int = SHARD_BYTES) -> None:
    """A pi0.5 directory in LeRobot's layout: config.json (a PI05Config with this policy's
    action interface, our PolicyConfig under "univlat"), the weights under the release's names
    (the VLM in its stored dtype, losslessly; the embedding once, as the release's
    `embed_tokens`), our modules beside, the tokenizer, our normalisation."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    assets: Pi05Assets = policy.pi05_assets
    vision = vision_prefix(policy.backbone.paligemma)
    state = policy.checkpoint_state_dict(inference_only)
    state.pop(LM_HEAD, None)  # tied: saved once, as the embedding
    src = getattr(policy, "_stored_dtypes", {})
    tensors = {}
    for k, v in state.items():
        v = v.detach()
        if k.startswith(BACKBONE) and not v.requires_grad and k in src:
            v = v.to(getattr(torch, src[k]))  # frozen, widened from this dtype: exact
        tensors[file_name(k, vision)] = v.cpu()
    write_weights(out, tensors, shard_bytes)
    views = getattr(policy, "camera_views", None) or assets.views
    (out / "config.json").write_text(json.dumps(
        release_config(policy.cfg, assets.release, views), indent=2))
    shutil.copytree(assets.tokenizer_dir, out / TOKENIZER_DIR, dirs_exist_ok=True)
    norm = normalizer or assets.normalizer
    if norm is not None:
        norm.save(out / NORMALIZATION)


def read_own_weights(path: str | Path, policy: Pi05Policy) -> dict[str, torch.Tensor]:
    """A pi0.5 checkpoint's tensors under our module names (resuming a run)."""
    stored = read_headers(Path(path), WRAPPERS, renamer(vision_prefix(policy.backbone.paligemma)))
    return dict(iter_tensors(stored, set(stored)))
