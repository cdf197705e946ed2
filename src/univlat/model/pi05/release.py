"""A released pi0.5's `config.json` -> our `PolicyConfig`, and back.

Two released layouts are read:

- **LeRobot** (`lerobot/pi05_base` and LeRobot fine-tunes): `config.json` is a `PI05Config`
  (`"type": "pi05"`: variants, `chunk_size`, `max_state_dim`/`max_action_dim`, flow-matching
  times, `image_resolution`, `empty_cameras`, `tokenizer_max_length`, features);
- **openpi's PyTorch conversion**: `config.json` holds `action_dim`, `action_horizon`,
  `paligemma_variant`, `action_expert_variant`, `precision`; the rest is pi0.5's defaults.

Gemma widths come from the variant names (`gemma_2b`, `gemma_300m`, openpi's `dummy`); a
checkpoint may define more under `univlat.gemma_variants` / `univlat.vision` (our tiny ones
do). A univlat fine-tune carries its whole `PolicyConfig` under `univlat.policy`.
"""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path
from typing import Any

from univlat.config import (
    GemmaShape,
    PolicyConfig,
    SiglipShape,
    make_config,
)
from univlat.model.release_io import CheckpointLayoutError, read_json

UNIVLAT_SECTION = "univlat"
#: openpi's `gemma.get_config` (the variants released pi0.5 checkpoints name)
GEMMA_VARIANTS: dict[str, GemmaShape] = {
    "gemma_2b": GemmaShape(width=2048, depth=18, mlp_dim=16_384, num_heads=8, num_kv_heads=1,
                           head_dim=256),
    "gemma_300m": GemmaShape(width=1024, depth=18, mlp_dim=4096, num_heads=8, num_kv_heads=1,
                             head_dim=256),
    "dummy": GemmaShape(width=64, depth=4, mlp_dim=128, num_heads=8, num_kv_heads=1,
                        head_dim=16),
}
#: the LeRobot PI05Config fields read (with pi0.5's defaults, for openpi's small config.json)
RELEASED_DEFAULTS: dict[str, Any] = {
    "type": "pi05", "paligemma_variant": "gemma_2b", "action_expert_variant": "gemma_300m",
    "dtype": "float32", "chunk_size": 50, "n_action_steps": 50, "max_state_dim": 32,
    "max_action_dim": 32, "num_inference_steps": 10, "time_sampling_beta_alpha": 1.5,
    "time_sampling_beta_beta": 1.0, "time_sampling_scale": 0.999,
    "time_sampling_offset": 0.001, "min_period": 4e-3, "max_period": 4.0,
    "image_resolution": [224, 224], "empty_cameras": 0, "tokenizer_max_length": 200,
}


@dataclasses.dataclass
class Pi05Release:
    """What a checkpoint directory says about itself."""

    path: Path
    layout: str  # lerobot | openpi
    config: dict[str, Any]  # the file as read
    fields: dict[str, Any]  # RELEASED_DEFAULTS filled from it

    @property
    def own(self) -> dict[str, Any] | None:
        """A univlat fine-tune's PolicyConfig."""
        return self.config.get(UNIVLAT_SECTION, {}).get("policy")

    def gemma(self, which: str) -> GemmaShape:
        name = self.fields[f"{which}_variant"]
        extra = self.config.get(UNIVLAT_SECTION, {}).get("gemma_variants", {})
        if name in extra:
            return GemmaShape(**extra[name])
        if name not in GEMMA_VARIANTS:
            raise CheckpointLayoutError(
                f"{self.path / 'config.json'}: {which}_variant {name!r}: expected one of "
                f"{sorted(GEMMA_VARIANTS) + sorted(extra)}")
        return copy.copy(GEMMA_VARIANTS[name])

    def vision(self) -> SiglipShape:
        extra = self.config.get(UNIVLAT_SECTION, {}).get("vision")
        shape = SiglipShape(**extra) if extra else SiglipShape()
        res = self.config.get("image_resolution")  # openpi's file does not say: 224 (or ours)
        if res is None:
            return shape
        if list(res) != [res[0], res[0]]:
            raise CheckpointLayoutError(f"{self.path / 'config.json'}: image_resolution {res}: "
                                        "PaliGemma takes square images")
        shape.image_size = int(res[0])
        return shape


def read_release(path: str | Path) -> Pi05Release:
    path = Path(path)
    cfg = read_json(path / "config.json", "the model's configuration")
    if cfg.get("type") == "pi05":
        layout = "lerobot"
    elif "action_expert_variant" in cfg and "action_horizon" in cfg:
        layout = "openpi"
    elif "pi0" in (cfg.get("type"), cfg.get("model_type")):
        raise CheckpointLayoutError(f"{path}: a pi0 checkpoint; univlat adapts pi0.5 (pi05)")
    else:
        raise CheckpointLayoutError(
            f"{path / 'config.json'}: neither LeRobot's PI05Config (\"type\": \"pi05\") nor "
            f"openpi's converted config (action_horizon, action_expert_variant); keys "
            f"{sorted(cfg)[:12]}")
    fields = dict(RELEASED_DEFAULTS)
    if layout == "lerobot":
        fields.update({k: cfg[k] for k in RELEASED_DEFAULTS if k in cfg})
    else:
        fields.update(chunk_size=int(cfg["action_horizon"]),
                      n_action_steps=int(cfg["action_horizon"]),
                      max_action_dim=int(cfg.get("action_dim", 32)),
                      max_state_dim=int(cfg.get("action_dim", 32)),
                      paligemma_variant=cfg.get("paligemma_variant", "gemma_2b"),
                      action_expert_variant=cfg["action_expert_variant"],
                      dtype=cfg.get("precision", "bfloat16"))
    return Pi05Release(path, layout, cfg, fields)


def image_feature_keys(release: Pi05Release) -> list[str]:
    """The released camera keys, in order (LeRobot's `input_features` of type VISUAL)."""
    feats = release.config.get("input_features", {}) or {}
    return [k for k, f in feats.items() if isinstance(f, dict) and f.get("type") == "VISUAL"]


def policy_config(release: Pi05Release, variant: str, *, state_dim: int | None = None,
                  action_dim: int | None = None, horizon: int | None = None,
                  **overrides: Any) -> PolicyConfig:
    """The pi05 preset with `variant` applied, its model fields taken from the release.

    `action_dim` / `horizon` None keep the release's (`max_action_dim`, `chunk_size`); the G1
    fine-tune asks for 64 and 40. The action projections are sized `max(action_dim, the
    release's max_action_dim)`: the released ones load when that is the release's, else they
    are new (re-initialised)."""
    f = release.fields
    Da = int(action_dim if action_dim is not None else f["max_action_dim"])
    H = int(horizon if horizon is not None else f["chunk_size"])
    Ds = int(state_dim if state_dim is not None else f["max_state_dim"])
    vlm, expert, vision = release.gemma("paligemma"), release.gemma("action_expert"), \
        release.vision()
    fields: dict[str, Any] = {
        "state_dim": Ds, "action_dim": Da,
        "head.action_horizon": H, "head.max_action_dim": max(Da, int(f["max_action_dim"])),
        "head.max_state_dim": max(Ds, int(f["max_state_dim"])),
        "head.num_inference_steps": int(f["num_inference_steps"]),
        "backbone.image_size": vision.image_size,
        "pi05.vlm": dataclasses.asdict(vlm), "pi05.expert": dataclasses.asdict(expert),
        "pi05.vision": dataclasses.asdict(vision),
        # the state as text: up to 4 tokens a number and its space (Gemma splits digits); a
        # wider state than the release's gets room for it and the instruction (positions are
        # rotary, so the length costs no weights)
        "pi05.max_token_len": max(int(f["tokenizer_max_length"]),
                                  160 + 4 * Ds if Ds > int(f["max_state_dim"]) else 0),
        "pi05.vocab_size": int(release.config.get(UNIVLAT_SECTION, {}).get("vocab_size",
                                                                           257_152)),
        "pi05.empty_cameras": int(f["empty_cameras"]),
        "pi05.time_beta_alpha": float(f["time_sampling_beta_alpha"]),
        "pi05.time_beta_beta": float(f["time_sampling_beta_beta"]),
        "pi05.time_scale": float(f["time_sampling_scale"]),
        "pi05.time_offset": float(f["time_sampling_offset"]),
        "pi05.min_period": float(f["min_period"]), "pi05.max_period": float(f["max_period"]),
        # the tactile pathway and predictors live at the expert's width
        "tactile.region_hidden_dim": min(512, expert.width),
        "tactile.temporal_dim": expert.width,
        "tactile.temporal_ff_dim": 2 * expert.width,
        "prediction.hidden_dim": min(512, expert.width),
    }
    fields.update(overrides)
    return make_config("pi05", variant, **fields)


def release_config(cfg: PolicyConfig, base: Pi05Release,
                   views: tuple[str, ...] | None = None) -> dict[str, Any]:
    """config.json of a fine-tune, in LeRobot's PI05Config form: the base's fields with this
    policy's action interface and cameras (`input_features`), our PolicyConfig (and any custom
    widths) under "univlat"."""
    out = dict(base.config) if base.layout == "lerobot" else {}
    out.update({k: v for k, v in base.fields.items() if k not in out})
    size = cfg.pi05.vision.image_size
    out.update(type="pi05", chunk_size=cfg.head.action_horizon,
               n_action_steps=cfg.head.action_horizon, max_action_dim=cfg.head.max_action_dim,
               max_state_dim=cfg.head.max_state_dim,
               num_inference_steps=cfg.head.num_inference_steps,
               tokenizer_max_length=cfg.pi05.max_token_len, empty_cameras=cfg.pi05.empty_cameras,
               image_resolution=[size, size])
    features = {f"observation.images.{v}": {"type": "VISUAL", "shape": [3, size, size]}
                for v in views or ()}
    features["observation.state"] = {"type": "STATE", "shape": [cfg.state_dim]}
    out["input_features"] = features
    out["output_features"] = {"action": {"type": "ACTION", "shape": [cfg.action_dim]}}
    section = dict(base.config.get(UNIVLAT_SECTION, {}))
    section["policy"] = cfg.to_dict()
    if views:
        section["views"] = list(views)
    out[UNIVLAT_SECTION] = section
    return out
