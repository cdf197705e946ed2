"""`univlat checkpoint inspect` for pi0.5: what the checkpoint is and what loading it into a
variant would do, from config.json and the safetensors headers (no weights are read)."""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

from univlat.model.pi05.checkpoint import WRAPPERS, plan_load
from univlat.model.pi05.release import read_release
from univlat.model.release_io import (
    CheckpointLayoutError,
    load_outcome_lines,
    module_of,
    parameters_by_module,
    read_headers,
)

#: the release's names (as the file spells them) -> module groups
MODULES = {
    "paligemma_with_expert.paligemma.model.vision_tower.": "VLM: SigLIP vision tower",
    "paligemma_with_expert.paligemma.model.multi_modal_projector.": "VLM: projector",
    "paligemma_with_expert.paligemma.model.language_model.": "VLM: Gemma (prefix)",
    "paligemma_with_expert.paligemma.lm_head.": "VLM: LM head (unused)",
    "paligemma_with_expert.gemma_expert.model.": "action expert: Gemma with adaRMS",
    "paligemma_with_expert.gemma_expert.lm_head.": "action expert: LM head (unused)",
    "action_in_proj.": "action expert: action projections",
    "action_out_proj.": "action expert: action projections",
    "time_mlp_": "action expert: time MLP",
    "tactile.": "tactile pathway and proprio token",
    "tactile_aux.": "predictors and EMA teachers (training only)",
}
#: our module names -> the same groups (for what loading would create)
OUR_MODULES = {"action_expert.action_": "action expert: action projections (re-initialised)",
               "tactile.": MODULES["tactile."], "tactile_aux.": MODULES["tactile_aux."]}


def inspect_checkpoint(path: str | Path, variant: str | None = None, *,
                       state_dim: int | None = None, action_dim: int | None = None,
                       horizon: int | None = None) -> dict[str, Any]:
    path = Path(path)
    release = read_release(path)
    stored = read_headers(path, WRAPPERS)
    params, dtypes = parameters_by_module(stored, MODULES)
    f, own = release.fields, release.own
    out: dict[str, Any] = {
        "path": str(path),
        "kind": (f"pi0.5, univlat fine-tune (variant {own['variant']})" if own else
                 f"pi0.5 ({release.layout} layout)"),
        "variants": {"vlm": f["paligemma_variant"], "expert": f["action_expert_variant"]},
        "vlm": vars(release.gemma("paligemma")), "expert": vars(release.gemma("action_expert")),
        "vision": vars(release.vision()),
        "actions": {"horizon": f["chunk_size"], "max_action_dim": f["max_action_dim"],
                    "max_state_dim": f["max_state_dim"],
                    "inference_steps": f["num_inference_steps"]},
        "dtypes": dtypes, "tensors": len(stored), "parameters": params,
        "parameters_total": sum(params.values()),
        "file_bytes": sum(p.stat().st_size for p in {t.file for t in stored.values()}),
    }
    load: dict[str, Any] = {"variant": variant or (own["variant"] if own else "no_tactile")}
    try:
        plan = plan_load(path, variant, state_dim=state_dim, action_dim=action_dim,
                         horizon=horizon)
    except (CheckpointLayoutError, FileNotFoundError, KeyError, ValueError) as err:
        load.update(ok=False, error=str(err))
    else:
        new = Counter(module_of(k, OUR_MODULES) for k in plan.new)
        load.update(ok=True, loaded=len(plan.names), ignored=dict(plan.ignored),
                    new=dict(new), state_dim=plan.cfg.state_dim,
                    action_dim=plan.cfg.action_dim, horizon=plan.cfg.head.action_horizon)
    out["load"] = load
    return out


def format_report(r: dict[str, Any]) -> str:
    v, e, s, a, load = r["vlm"], r["expert"], r["vision"], r["actions"], r["load"]
    lines = [f"{r['path']}: {r['kind']}",
             f"  VLM: PaliGemma, SigLIP {s['num_layers']} x {s['hidden_size']} at "
             f"{s['image_size']} px (patch {s['patch_size']}), Gemma "
             f"{r['variants']['vlm']} {v['depth']} x {v['width']}",
             f"  action expert: Gemma {r['variants']['expert']} {e['depth']} x {e['width']} "
             f"(adaRMS), {e['num_heads']} heads / {e['num_kv_heads']} kv x {e['head_dim']}; "
             f"horizon {a['horizon']}, actions {a['max_action_dim']}, state "
             f"{a['max_state_dim']}, {a['inference_steps']} Euler steps",
             f"  {r['tensors']} tensors, {r['parameters_total'] / 1e6:.1f} M parameters, "
             f"{r['file_bytes'] / 2**20:.1f} MiB, dtypes {r['dtypes']}"]
    for name, n in r["parameters"].items():
        lines.append(f"    {n / 1e6:10.2f} M  {name}")
    lines += load_outcome_lines(load, f"state {load.get('state_dim')}, action "
                                f"{load.get('action_dim')}, horizon {load.get('horizon')}")
    return "\n".join(lines)
