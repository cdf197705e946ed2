"""`--policy.type univlat`: which variant, on which base checkpoint, for which skin.

The recipe (optimiser, schedule, clipping) is the paper's for the base's family, as `univlat
train --base` uses it; the `optimizer_*` / `scheduler_*` fields override it.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path

from lerobot.configs import FeatureType, NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig
from lerobot.optim.schedulers import LRSchedulerConfig
from torch.optim import Optimizer
from torch.optim.lr_scheduler import LambdaLR

from univlat.config import VARIANT_BACKBONES, VARIANTS, OptimConfig, PolicyConfig, make_config
from univlat.model.checkpoint_io import release_kind
from univlat.model.lerobot_adapter import ACTION, STATE, TACTILE_PREFIX, observation_offsets
from univlat.tactile.layout import load_layout
from univlat.train.schedule import lr_factor

STATE_KEY, ACTION_KEY = STATE, ACTION
#: the univlat preset whose recipe and widths a base family trains with
PRESET_OF_KIND = {"gr00t": "gr00t", "pi05": "pi05"}


@functools.lru_cache(maxsize=16)
def _variant_config(base: str, variant: str) -> PolicyConfig:
    kind = release_kind(base)
    if kind is None:
        raise ValueError(f"policy.base={base!r}: neither a GR00T N1.7 nor a pi0.5 checkpoint "
                         "directory (`univlat checkpoint inspect` says what it is)")
    return make_config(PRESET_OF_KIND[kind], variant)


@LRSchedulerConfig.register_subclass("univlat_recipe")
@dataclass
class UniVLaTRecipeSchedulerConfig(LRSchedulerConfig):
    """The paper's schedules: warmup, then cosine to 0 (GR00T) or constant (pi0.5)."""

    num_warmup_steps: int | None = None  # None: warmup_ratio of the run
    warmup_ratio: float = 0.05
    schedule: str = "cosine"  # cosine | constant

    def build(self, optimizer: Optimizer, num_training_steps: int) -> LambdaLR:
        if self.schedule not in ("cosine", "constant"):
            raise ValueError(f"scheduler.schedule: expected 'cosine' or 'constant', got "
                             f"{self.schedule!r}")
        recipe = OptimConfig(schedule=self.schedule, warmup_ratio=self.warmup_ratio,
                             warmup_steps=self.num_warmup_steps or 0)
        return LambdaLR(optimizer, lambda step: lr_factor(step, recipe, num_training_steps))


@PreTrainedConfig.register_subclass("univlat")
@dataclass
class UniVLaTConfig(PreTrainedConfig):
    """Uni-VLaT on a pretrained VLA: the tactile pathway and (per variant) tactile-anchored
    prediction, on a released GR00T N1.7 or pi0.5 checkpoint (or a univlat fine-tune)."""

    base: str | None = None  # the checkpoint directory; its frozen VLM is read from it
    variant: str = "univlat"  # no_tactile | tactile_no_pred | tactile_pred | univlat | ablations
    layout: str = "jq_garment"  # the skin layout: the JQ garment, or a layout JSON file
    deadband: float = 2.0  # counts below this after the baseline are noise
    baseline_frames: int = 10  # an episode's baseline: the mean of its first frames
    embodiment: str = "new_embodiment"  # GR00T: the projector row a new robot trains
    seed: int = 42  # initialisation of the new (tactile, predictive) modules

    chunk_size: int = 40  # 40 SONIC motion tokens per chunk (0.8 s at 50 Hz)
    n_action_steps: int = 16  # tokens played per prediction (the sim's default)
    num_inference_steps: int | None = None  # flow integration steps (None: the base's)

    normalization_mapping: dict[str, NormalizationMode] = field(default_factory=lambda: {
        "VISUAL": NormalizationMode.IDENTITY,  # the VLM's own image transforms apply
        "STATE": NormalizationMode.QUANTILES,  # q01/q99 as GR00T N1.7 and pi0.5 train
        "ACTION": NormalizationMode.QUANTILES,
    })

    optimizer_lr: float | None = None  # None: the recipe's (GR00T 1e-4, pi0.5 5e-5)
    optimizer_weight_decay: float | None = None
    optimizer_grad_clip_norm: float | None = None
    scheduler_warmup_steps: int | None = None  # None: the recipe's

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.variant not in VARIANTS or self.variant in VARIANT_BACKBONES:
            allowed = [v for v in VARIANTS if v not in VARIANT_BACKBONES]
            raise ValueError(f"policy.variant: expected one of {allowed}, got {self.variant!r}")
        if not 1 <= self.n_action_steps <= self.chunk_size:
            raise ValueError(f"policy.n_action_steps: expected 1..{self.chunk_size}, got "
                             f"{self.n_action_steps}")
        if self.chunk_size != 40:
            raise ValueError(f"policy.chunk_size: the G1 interface predicts 40 tokens, got "
                             f"{self.chunk_size}")
        load_layout(self.layout)  # a bad layout file fails here, not after the base loads

    # -- what the variant reads --------------------------------------------------------------
    @property
    def policy_config(self) -> PolicyConfig:
        if not self.base:
            raise ValueError("policy.base: give the GR00T N1.7 or pi0.5 checkpoint directory "
                             "(`univlat checkpoint make-tiny DIR` writes a small one)")
        return _variant_config(str(Path(self.base).expanduser()), self.variant)

    @property
    def history(self) -> int:
        return self.policy_config.tactile.history if self.policy_config.use_tactile else 1

    @property
    def futures(self) -> int:
        cfg = self.policy_config
        return cfg.prediction.horizon if cfg.prediction.modalities else 0

    @property
    def observation_delta_indices(self) -> list[int]:
        return observation_offsets(self.history, self.futures)

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.chunk_size))

    @property
    def reward_delta_indices(self) -> None:
        return None

    @property
    def tactile_features(self) -> dict:
        return {k: f for k, f in self.input_features.items() if k.startswith(TACTILE_PREFIX)}

    def validate_features(self) -> None:
        if not self.image_features:
            raise ValueError("univlat: the inputs have no camera (observation.images.*)")
        if self.robot_state_feature is None:
            raise ValueError(f"univlat: the inputs have no {STATE_KEY!r}")
        if self.action_feature is None:
            raise ValueError(f"univlat: the outputs have no {ACTION_KEY!r}")
        if not self.policy_config.use_tactile:
            return
        layout = load_layout(self.layout)
        for d in layout.devices:
            f = self.input_features.get(TACTILE_PREFIX + d.name)
            if f is None:
                raise ValueError(f"univlat: layout {layout.name!r} needs "
                                 f"{TACTILE_PREFIX + d.name!r}; the inputs have "
                                 f"{sorted(self.input_features)}")
            if f.type is not FeatureType.STATE or tuple(f.shape) != (d.channels,):
                raise ValueError(f"{TACTILE_PREFIX + d.name}: expected a STATE feature of shape "
                                 f"({d.channels},), got {f.type} {tuple(f.shape)}")

    # -- the recipe ----------------------------------------------------------------------------
    def get_optimizer_preset(self) -> AdamWConfig:
        o = self.policy_config.optim
        return AdamWConfig(
            lr=o.lr if self.optimizer_lr is None else self.optimizer_lr,
            betas=tuple(o.betas),
            weight_decay=(o.weight_decay if self.optimizer_weight_decay is None
                          else self.optimizer_weight_decay),
            grad_clip_norm=(o.grad_clip if self.optimizer_grad_clip_norm is None
                            else self.optimizer_grad_clip_norm))

    def get_scheduler_preset(self) -> UniVLaTRecipeSchedulerConfig:
        o = self.policy_config.optim
        warmup = self.scheduler_warmup_steps
        if warmup is None and o.warmup_steps > 0:
            warmup = o.warmup_steps
        return UniVLaTRecipeSchedulerConfig(num_warmup_steps=warmup,
                                            warmup_ratio=o.warmup_ratio, schedule=o.schedule)


__all__ = ["UniVLaTConfig", "UniVLaTRecipeSchedulerConfig"]
