"""`univlat checkpoint inspect`: what a checkpoint is, and what loading it into a variant would
do, from its config, sidecars and safetensors headers (no weights are read)."""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

from univlat.model.gr00t.checkpoint import (
    AUX_PREFIX,
    IGNORED,
    TACTILE,
    UNIVLAT_SECTION,
    CheckpointLayoutError,
    plan_load,
    read_headers,
)
from univlat.model.gr00t.release import DEFAULT_TAG, read_release_config
from univlat.model.release_io import load_outcome_lines, module_of, parameters_by_module

#: module groups parameter counts are reported by (longest prefix wins)
MODULES = {
    "backbone.model.model.visual.": "backbone: vision tower (Qwen3-VL ViT + mergers)",
    "backbone.model.model.language_model.": "backbone: LLM (kept layers, embedding, norm)",
    "backbone.model.lm_head.": "backbone: LM head (tied, unused)",
    "action_head.model.": "action head: DiT",
    "action_head.vl_self_attention.": "action head: VL self-attention",
    "action_head.vlln.": "action head: VL layer norm",
    "action_head.state_encoder.": "action head: state encoder (per embodiment)",
    "action_head.action_encoder.": "action head: action encoder (per embodiment)",
    "action_head.action_decoder.": "action head: action decoder (per embodiment)",
    "action_head.position_embedding.": "action head: position embedding",
    TACTILE: "tactile pathway",
    AUX_PREFIX: "predictors and EMA teachers (training only)",
}


def inspect_checkpoint(path: str | Path, variant: str | None = None, tag: str = DEFAULT_TAG
                       ) -> dict[str, Any]:
    path = Path(path)
    cfg = read_release_config(path)
    own = cfg.get(UNIVLAT_SECTION)
    stored = read_headers(path)
    params, dtypes = parameters_by_module(stored, MODULES)
    dit = cfg.get("diffusion_model_cfg") or {}
    vl = cfg.get("vl_self_attention_cfg") or {}
    out: dict[str, Any] = {
        "path": str(path),
        "kind": ("GR00T N1.7, univlat fine-tune (variant " + own["variant"] + ")" if own
                 else "GR00T N1.7 (released layout)"),
        "model_name": cfg.get("model_name"),
        "backbone": {"llm_layers_kept": cfg.get("select_layer"),
                     "width": cfg.get("backbone_embedding_dim")},
        "head": {"dit_layers": dit.get("num_layers"), "heads": dit.get("num_attention_heads"),
                 "head_dim": dit.get("attention_head_dim"),
                 "width": cfg.get("input_embedding_dim"),
                 "vl_self_attention_layers": vl.get("num_layers", 0),
                 "action_horizon": cfg.get("action_horizon"),
                 "max_state_dim": cfg.get("max_state_dim"),
                 "max_action_dim": cfg.get("max_action_dim"),
                 "embodiment_rows": cfg.get("max_num_embodiments"),
                 "inference_steps": cfg.get("num_inference_timesteps")},
        "dtypes": dtypes, "tensors": len(stored),
        "parameters": params, "parameters_total": sum(params.values()),
        "file_bytes": sum(f.stat().st_size for f in {t.file for t in stored.values()}),
    }
    load: dict[str, Any] = {"variant": variant or (own["variant"] if own else "no_tactile"),
                            "embodiment": tag}
    try:
        plan = plan_load(path, variant, tag=tag, processor=False, download=False)
    except (CheckpointLayoutError, FileNotFoundError, KeyError, ValueError) as err:
        load.update(ok=False, error=str(err))
    else:
        a = plan.assets
        out["embodiments"] = dict(sorted(a.embodiment_ids.items(), key=lambda kv: kv[1]))
        out["statistics_tags"] = sorted(a.statistics)
        out["model_dir"] = str(a.model_dir)
        new = Counter(module_of(k, MODULES) for k in plan.new)
        load.update(ok=True, embodiment_id=a.embodiment_id, loaded=len(plan.names),
                    ignored={k: v for k, v in IGNORED.items() if k in plan.stored},
                    new=dict(new), state_dim=plan.cfg.state_dim,
                    action_dim=plan.cfg.action_dim)
    out["load"] = load
    return out


def format_report(r: dict[str, Any]) -> str:
    h, b, load = r["head"], r["backbone"], r["load"]
    lines = [f"{r['path']}: {r['kind']}",
             f"  backbone: {r['model_name']} ({r.get('model_dir', 'not found locally')}), "
             f"{b['llm_layers_kept']} LLM layers kept, width {b['width']}",
             f"  action head: DiT {h['dit_layers']} layers x {h['heads']} heads x "
             f"{h['head_dim']} (width {h['width']}), VL self-attention "
             f"{h['vl_self_attention_layers']} layers, horizon {h['action_horizon']}, "
             f"state/action {h['max_state_dim']}/"
             f"{h['max_action_dim']}, {h['embodiment_rows']} embodiment rows, "
             f"{h['inference_steps']} Euler steps",
             f"  {r['tensors']} tensors, {r['parameters_total'] / 1e6:.1f} M parameters, "
             f"{r['file_bytes'] / 2**20:.1f} MiB, dtypes {r['dtypes']}"]
    for name, n in r["parameters"].items():
        lines.append(f"    {n / 1e6:10.2f} M  {name}")
    if "embodiments" in r:
        tags = ", ".join(f"{t}={i}" for t, i in r["embodiments"].items())
        lines.append(f"  embodiments: {tags}; statistics for {r['statistics_tags'] or 'none'}")
    lines += load_outcome_lines(load, f"{load.get('embodiment')}, projector row "
                                f"{load.get('embodiment_id')}, state {load.get('state_dim')}, "
                                f"action {load.get('action_dim')}")
    return "\n".join(lines)
