"""Configuration as data: presets (widths of the paper's appendix) and variants (its ablations).

A `PolicyConfig` fully determines the module tree, so a checkpoint's `config.json` is enough to
rebuild the model. Variants never fork code; they only set fields here.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

# The JQ garment of the paper, after preprocessing: six torso patches (taxels per patch) and two
# sleeves pooled around the circumference (16 axial rings each). Region order is fixed.
JQ_REGION_NAMES: tuple[str, ...] = (
    "chest",  # 6 x 8
    "central_back",  # 5 x 8
    "left_upper_back",  # 2 x 4
    "right_upper_back",  # 2 x 4
    "left_shoulder",  # 1 x 4
    "right_shoulder",  # 1 x 4
    "left_arm",  # 16 axial x 16 circumferential, pooled -> 16
    "right_arm",
)
JQ_REGION_DIMS: tuple[int, ...] = (48, 40, 8, 8, 4, 4, 16, 16)

VARIANTS: tuple[str, ...] = (
    "no_tactile",
    "tactile_no_pred",
    "tactile_pred",
    "univlat",
    "multimodal_input_pred",
    "pre_dit_tactile_pred",
    "delta_targets",
    "diffusion_policy",  # the from-scratch baseline (Chi et al. 2023): own encoder, U-Net, DDPM
)
#: variants that bring their own (trainable) image encoder instead of a frozen pretrained one
VARIANT_BACKBONES: dict[str, str] = {"diffusion_policy": "scratch"}
PRESETS: tuple[str, ...] = ("tiny", "gr00t", "pi05")
MODALITIES: tuple[str, ...] = ("tactile", "proprio", "visual")


class ConfigError(ValueError):
    """A configuration value a user gave is invalid; the message names key, expected, actual."""


@dataclass
class TactileConfig:
    """Spatial encoder (region MLPs + learned-query cross-attention) and temporal encoder."""

    region_names: tuple[str, ...] = JQ_REGION_NAMES
    region_dims: tuple[int, ...] = JQ_REGION_DIMS
    region_hidden_dim: int = 512
    num_tokens: int = 8  # learned queries = tactile tokens per frame
    num_heads: int = 8
    history: int = 4  # frames t-3..t
    temporal_dim: int = 512  # == token width means no projection (pi0.5 adaptation)
    temporal_heads: int = 8
    temporal_ff_dim: int = 1024
    temporal_layers: int = 1
    gate_init: float = 0.1  # small: inserted tokens start as a gentle perturbation of the trunk

    @property
    def feature_dim(self) -> int:
        return sum(self.region_dims)


@dataclass
class UnetConfig:
    """Conditional 1D temporal U-Net + DDPM of Diffusion Policy (Chi et al. 2023), the
    from-scratch baseline's head (`head.kind = "unet_ddpm"`); the DiT head ignores it."""

    down_dims: tuple[int, ...] = (256, 512, 1024)  # channels per level; len-1 halvings of H
    kernel_size: int = 5
    n_groups: int = 8  # GroupNorm groups; every width must be a multiple
    step_embed_dim: int = 128  # sinusoidal diffusion-step embedding width
    train_steps: int = 100  # DDPM steps, squared-cosine ("squaredcos_cap_v2") beta schedule
    inference_steps: int = 10  # DDIM steps at deployment (eta = 0, no clipping)
    state_cond_dim: int = 64  # state MLP output in the global conditioning
    tactile_cond_dim: int = 128  # flattened-tactile-history MLP output in the conditioning


PROJECTOR_INITS = ("fan_in", "gr00t")  # see model.layers.projector_std


@dataclass
class ActionHeadConfig:
    """Flow-matching DiT head in the structure (and key names) of Isaac-GR00T's, or (`kind`)
    the baseline's U-Net (`unet`)."""

    kind: str = "dit_flow"  # dit_flow | unet_ddpm (the diffusion_policy baseline)
    input_embedding_dim: int = 1536  # DiT width = heads x head_dim
    hidden_size: int = 1024  # state-encoder hidden and action-decoder input widths
    num_layers: int = 32
    num_heads: int = 32
    head_dim: int = 48
    output_dim: int = 1024
    backbone_embedding_dim: int = 2048  # cross-attention key/value width
    vl_self_attention_layers: int = 4
    vl_self_attention_heads: int = 32
    vl_self_attention_head_dim: int = 64
    vl_self_attention_dropout: float = 0.2
    alternate_vl_attention: bool = True  # even blocks alternate text / image tokens (N1.6+)
    attend_text_every_n_blocks: int = 2  # cross block i attends text when i % (2n) == 0
    max_state_dim: int = 132
    max_action_dim: int = 132
    action_horizon: int = 40
    max_seq_len: int = 1024
    num_embodiments: int = 32
    embodiment_id: int = 11  # unitree_g1_sonic in the released N1.7 projector table
    num_inference_steps: int = 4
    noise_beta_alpha: float = 1.5
    noise_beta_beta: float = 1.0
    noise_s: float = 0.999
    num_timestep_buckets: int = 1000
    dropout: float = 0.2
    # GR00T N1.7's dataflow by default; the alternatives are documented options
    state_dropout_prob: float = 0.2  # training: the encoded state token zeroed per sample
    state_history_length: int = 1  # states flattened into the one state token
    use_vlln: bool = True  # LayerNorm on the VL features before the trunk
    add_pos_embed: bool = True  # learned positions on the action tokens
    vl_self_attention_masked: bool = False  # upstream attends over padding too
    strict_action_padding: bool = False  # hide padded action steps from self-attention
    # initial std of the state/action projectors: "fan_in" (1/sqrt(in), a head trained from
    # scratch learns to denoise) or "gr00t" (upstream's 0.02); a loaded checkpoint overwrites
    projector_init: str = "fan_in"
    unet: UnetConfig = field(default_factory=UnetConfig)

    @property
    def width(self) -> int:
        return self.num_heads * self.head_dim


@dataclass
class GemmaShape:
    """One Gemma transformer's widths (openpi's `gemma.get_config` variants)."""

    width: int = 2048
    depth: int = 18
    mlp_dim: int = 16_384
    num_heads: int = 8
    num_kv_heads: int = 1
    head_dim: int = 256


@dataclass
class SiglipShape:
    """The SigLIP vision tower's widths (So400m/14 at 224 px in every released pi0.5)."""

    hidden_size: int = 1152
    num_layers: int = 27
    num_heads: int = 16
    intermediate_size: int = 4304
    patch_size: int = 14
    image_size: int = 224


@dataclass
class Pi05Config:
    """pi0.5 (`head.kind = "pi05_expert"`): a PaliGemma prefix (SigLIP + Gemma 2B) and a Gemma
    action expert with adaptive RMSNorm, attending jointly in every layer. Horizon, action width
    and integration steps are `head.action_horizon`, `head.max_action_dim`,
    `head.num_inference_steps`."""

    vlm: GemmaShape = field(default_factory=GemmaShape)
    expert: GemmaShape = field(default_factory=lambda: GemmaShape(width=1024, mlp_dim=4096))
    vision: SiglipShape = field(default_factory=SiglipShape)
    vocab_size: int = 257_152
    rope_theta: float = 10_000.0
    rms_norm_eps: float = 1e-6
    max_token_len: int = 200  # prompt tokens, padded on the right
    discrete_state_input: bool = True  # the state as 256-bin text in the prompt
    empty_cameras: int = 0  # image slots beyond the views, filled with -1 and masked
    tokenizer: str = "google/paligemma-3b-pt-224"  # a local directory or a hub id
    # flow matching (t = 1 is noise): t ~ Beta(alpha, beta) * scale + offset in training
    time_beta_alpha: float = 1.5
    time_beta_beta: float = 1.0
    time_scale: float = 0.999
    time_offset: float = 0.001
    min_period: float = 4e-3  # sinusoidal time embedding
    max_period: float = 4.0


@dataclass
class PredictionConfig:
    """Tactile-anchored prediction of future latents (training only)."""

    horizon: int = 4  # K future steps
    hidden_dim: int = 512
    lambda_tactile: float = 0.05
    lambda_proprio: float = 0.005
    lambda_visual: float = 0.005
    beta: float = 1.0  # weight of the SmoothL1 magnitude term
    ema_decay: float = 0.99
    context: str = "post_dit"  # post_dit | pre_dit | multimodal_input
    targets: str = "absolute"  # absolute | delta

    def weight(self, modality: str) -> float:
        return float(getattr(self, f"lambda_{modality}"))

    @property
    def modalities(self) -> tuple[str, ...]:
        """Modalities with a predictor; a zero weight means the predictor is never built."""
        return tuple(m for m in MODALITIES if self.weight(m) > 0)


@dataclass
class BackboneConfig:
    """Which vision(-language) encoder supplies features (see `model/backbone.py`)."""

    # embedded (frozen MiniLM + EfficientNet-Lite0) | toy (frozen random, for tests) |
    # scratch (a trainable CNN per view from random init, no text: the diffusion_policy baseline)
    # | qwen3vl (GR00T N1.7's Cosmos-Reason2 / Qwen3-VL, from `model_name`)
    kind: str = "embedded"
    model_name: str = ""  # qwen3vl: a local directory or a hub id in the local cache
    select_layer: int = 16  # qwen3vl: LLM layers kept; the feature is the last one's output
    dtype: str = "auto"  # qwen3vl: auto (bf16 where the device has it) | bfloat16 | float32
    image_size: int = 64
    num_views: int = 2
    max_text_tokens: int = 48
    # toy backbone widths (the embedded one fixes its own: 384 text, 1280 image)
    toy_text_dim: int = 64
    toy_image_dim: int = 64
    toy_patch: int = 16
    # scratch encoder (`model/scratch_encoder.py`): stride-2 GroupNorm conv stages, spatial
    # softmax keypoints, a linear map to the per-view feature; random crop in training
    scratch_channels: tuple[int, ...] = (32, 64, 128)
    scratch_keypoints: int = 32
    scratch_feature_dim: int = 64
    scratch_crop_fraction: float = 0.9


@dataclass
class OptimConfig:
    """The paper's recipe (Isaac-GR00T column of its training-settings table)."""

    lr: float = 1e-4
    schedule: str = "cosine"  # cosine | constant (warmup + constant, the pi0.5 recipe)
    warmup_ratio: float = 0.05
    warmup_steps: int = 0  # > 0 overrides warmup_ratio
    weight_decay: float = 1e-5
    betas: tuple[float, float] = (0.95, 0.999)
    grad_clip: float = 1.0
    steps: int = 50_000
    batch_size: int = 64  # global
    grad_accum: int = 1
    seed: int = 42
    # upstream (HF Trainer) decays neither biases nor LayerNorm parameters; True decays all
    decay_norms_and_biases: bool = False


@dataclass
class PolicyConfig:
    preset: str = "gr00t"
    variant: str = "univlat"
    use_tactile: bool = True
    state_dim: int = 46  # 29 joints + 14 hand placeholders + 3 projected gravity
    action_dim: int = 64  # SONIC motion token
    tactile: TactileConfig = field(default_factory=TactileConfig)
    head: ActionHeadConfig = field(default_factory=ActionHeadConfig)
    prediction: PredictionConfig = field(default_factory=PredictionConfig)
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    pi05: Pi05Config = field(default_factory=Pi05Config)

    @property
    def token_width(self) -> int:
        """Width of the trunk's tokens, where the tactile tokens join: the DiT's, or pi0.5's
        action expert's."""
        return self.pi05.expert.width if self.head.kind == "pi05_expert" else self.head.width

    def validate(self) -> PolicyConfig:
        _expect("preset", self.preset, PRESETS)
        _expect("variant", self.variant, VARIANTS)
        _expect("prediction.context", self.prediction.context,
                ("post_dit", "pre_dit", "multimodal_input"))
        _expect("prediction.targets", self.prediction.targets, ("absolute", "delta"))
        _expect("backbone.kind", self.backbone.kind,
                ("embedded", "toy", "scratch", "qwen3vl", "paligemma"))
        _expect("backbone.dtype", self.backbone.dtype, ("auto", "bfloat16", "float32"))
        _expect("head.kind", self.head.kind, ("dit_flow", "unet_ddpm", "pi05_expert"))
        _expect("optim.schedule", self.optim.schedule, ("cosine", "constant"))
        if self.head.kind == "unet_ddpm" or self.variant == "diffusion_policy":
            self._validate_diffusion_policy()
        elif (self.head.kind == "pi05_expert") != (self.backbone.kind == "paligemma"):
            raise ConfigError(f"head.kind={self.head.kind!r} with backbone.kind="
                              f"{self.backbone.kind!r}: pi0.5's action expert attends jointly "
                              "with the PaliGemma prefix; the two come together "
                              "(head.kind='pi05_expert', backbone.kind='paligemma')")
        elif self.backbone.kind == "qwen3vl" and not self.backbone.model_name:
            raise ConfigError("backbone.kind='qwen3vl' needs backbone.model_name (a local "
                              "Qwen3-VL directory or hub id, e.g. the GR00T checkpoint's "
                              "model_name)")
        elif self.backbone.kind == "scratch":
            raise ConfigError(
                f"variant {self.variant!r}: backbone.kind='scratch' gives no VL tokens for the "
                "DiT head; it belongs to the diffusion_policy variant (head.kind='unet_ddpm')")
        t, h = self.tactile, self.head
        if h.kind == "pi05_expert":
            self._validate_pi05()
        if len(t.region_names) != len(t.region_dims):
            raise ConfigError(
                f"tactile.region_names has {len(t.region_names)} entries but tactile.region_dims "
                f"has {len(t.region_dims)}; expected one dimension per region"
            )
        for key, value, div in (
            ("tactile.num_heads", t.num_heads, self.token_width),
            ("tactile.temporal_heads", t.temporal_heads, t.temporal_dim),
        ):
            if div % value:
                raise ConfigError(f"{key}={value} must divide the width {div}")
        if self.state_dim > h.max_state_dim:
            raise ConfigError(
                f"state_dim={self.state_dim} exceeds head.max_state_dim={h.max_state_dim}")
        if self.action_dim > h.max_action_dim:
            raise ConfigError(
                f"action_dim={self.action_dim} exceeds head.max_action_dim={h.max_action_dim}"
            )
        if h.kind == "dit_flow" and h.alternate_vl_attention and h.num_layers < 3:
            raise ConfigError(
                f"head.num_layers={h.num_layers} with head.alternate_vl_attention=true: the "
                "image tokens are first attended by block 2, so at least 3 layers are needed"
            )
        if h.attend_text_every_n_blocks < 1:
            raise ConfigError(f"head.attend_text_every_n_blocks must be >= 1, got "
                              f"{h.attend_text_every_n_blocks}")
        if not 0.0 <= h.state_dropout_prob < 1.0:
            raise ConfigError(f"head.state_dropout_prob must be in [0, 1), got "
                              f"{h.state_dropout_prob}")
        if h.state_history_length < 1:
            raise ConfigError(f"head.state_history_length must be >= 1, got "
                              f"{h.state_history_length}")
        if h.projector_init not in PROJECTOR_INITS:
            raise ConfigError(f"head.projector_init: expected one of {PROJECTOR_INITS}, got "
                              f"{h.projector_init!r}")
        if not 0 <= h.embodiment_id < h.num_embodiments:
            raise ConfigError(
                f"head.embodiment_id={h.embodiment_id} must be in [0, {h.num_embodiments})"
            )
        if self.prediction.modalities and not self.use_tactile and \
                self.prediction.context != "multimodal_input":
            raise ConfigError(
                f"variant {self.variant!r}: tactile-anchored prediction needs use_tactile=True"
            )
        if not 0.0 < self.prediction.ema_decay < 1.0:
            raise ConfigError(
                f"prediction.ema_decay must be in (0, 1), got {self.prediction.ema_decay}"
            )
        return self

    def _validate_pi05(self) -> None:
        p = self.pi05
        for name, g in (("pi05.vlm", p.vlm), ("pi05.expert", p.expert)):
            if g.num_heads % g.num_kv_heads:
                raise ConfigError(f"{name}.num_kv_heads={g.num_kv_heads} must divide "
                                  f"{name}.num_heads={g.num_heads}")
        for key in ("num_heads", "num_kv_heads", "head_dim", "depth"):
            a, b = getattr(p.vlm, key), getattr(p.expert, key)
            if a != b:
                raise ConfigError(f"pi05.expert.{key}={b} must equal pi05.vlm.{key}={a}: the "
                                  "expert and the VLM share one attention in every layer")
        if p.vision.image_size % p.vision.patch_size:
            raise ConfigError(f"pi05.vision.image_size={p.vision.image_size} must be a multiple "
                              f"of pi05.vision.patch_size={p.vision.patch_size}")
        if p.max_token_len < 8:
            raise ConfigError(f"pi05.max_token_len must be >= 8, got {p.max_token_len}")
        if self.prediction.context == "multimodal_input" and self.prediction.modalities and \
                not self.use_tactile:
            raise ConfigError("pi0.5 has no state token without the tactile pathway: the "
                              "multimodal_input context needs use_tactile=True")

    def _validate_diffusion_policy(self) -> None:
        """The from-scratch baseline is one combination: its own encoder, the U-Net, no aux."""
        if self.variant != "diffusion_policy" or self.head.kind != "unet_ddpm":
            raise ConfigError(f"head.kind={self.head.kind!r} with variant {self.variant!r}: the "
                              "U-Net head is the diffusion_policy variant and only that")
        if self.backbone.kind != "scratch":
            raise ConfigError(
                f"variant 'diffusion_policy' trains its image encoder from scratch: backbone.kind "
                f"must be 'scratch', got {self.backbone.kind!r}")
        if self.prediction.modalities:
            raise ConfigError(
                "variant 'diffusion_policy' has no tactile-anchored predictors: "
                f"prediction.lambda_* must be 0, got {list(self.prediction.modalities)} > 0")
        u, b, H = self.head.unet, self.backbone, self.head.action_horizon
        if not u.down_dims or any(d % u.n_groups for d in u.down_dims):
            raise ConfigError(f"head.unet.down_dims={list(u.down_dims)}: expected one or more "
                              f"widths, each a multiple of head.unet.n_groups={u.n_groups}")
        if H % 2 ** (len(u.down_dims) - 1):
            raise ConfigError(f"head.action_horizon={H} must be divisible by "
                              f"{2 ** (len(u.down_dims) - 1)}: the U-Net halves it "
                              f"{len(u.down_dims) - 1} times (head.unet.down_dims)")
        if not 1 <= u.inference_steps <= u.train_steps:
            raise ConfigError(f"head.unet.inference_steps={u.inference_steps} must be in "
                              f"[1, head.unet.train_steps={u.train_steps}]")
        if not b.scratch_channels or any(c % 8 for c in b.scratch_channels):
            raise ConfigError(f"backbone.scratch_channels={list(b.scratch_channels)}: expected "
                              "one or more widths, each a multiple of 8 (GroupNorm groups)")
        if not 0.0 < b.scratch_crop_fraction <= 1.0:
            raise ConfigError(f"backbone.scratch_crop_fraction must be in (0, 1], got "
                              f"{b.scratch_crop_fraction}")

    # -- serialisation -------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PolicyConfig:
        return _build(cls, data, "").validate()

    @classmethod
    def load(cls, path: str | Path) -> PolicyConfig:
        try:
            data = json.loads(Path(path).read_text())
        except json.JSONDecodeError as err:
            raise ConfigError(f"{path}: not valid JSON ({err})") from err
        return cls.from_dict(data)


def _expect(key: str, value: Any, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ConfigError(f"{key}: expected one of {list(allowed)}, got {value!r}")


def _build(cls: type, data: dict[str, Any], prefix: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix or 'config'}: expected an object, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(
            f"{prefix or 'config'}: unknown key(s) {unknown}; expected a subset of {sorted(fields)}"
        )
    kwargs = {}
    for name, value in data.items():
        f = fields[name]
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        if dataclasses.is_dataclass(default):
            kwargs[name] = _build(type(default), value, f"{prefix}{name}.")
        elif isinstance(default, tuple):
            kwargs[name] = tuple(value)
        else:
            kwargs[name] = value
    return cls(**kwargs)


# -- presets ------------------------------------------------------------------------------------
def _preset(name: str) -> PolicyConfig:
    if name == "gr00t":
        return PolicyConfig(preset="gr00t")
    if name == "pi05":
        # pi0.5 itself (PaliGemma prefix + Gemma 300M expert); the tactile pathway at the
        # expert's native 1024 (regional MLP d_r -> 512 -> 1024, temporal block at 1024 with a
        # 1024 -> 2048 -> 1024 feed-forward); the paper's pi0.5 recipe, with openpi's AdamW betas
        return PolicyConfig(
            preset="pi05",
            tactile=TactileConfig(temporal_dim=1024, temporal_heads=8, temporal_ff_dim=2048),
            head=ActionHeadConfig(kind="pi05_expert", num_inference_steps=10, max_state_dim=64,
                                  max_action_dim=64, num_embodiments=1, embodiment_id=0,
                                  state_dropout_prob=0.0),
            backbone=BackboneConfig(kind="paligemma", image_size=224),
            optim=OptimConfig(lr=5e-5, schedule="constant", warmup_steps=1000,
                              weight_decay=1e-10, betas=(0.9, 0.95),
                              decay_norms_and_biases=True),
        )
    if name == "tiny":
        return PolicyConfig(
            preset="tiny",
            # the tiny trunk is trained from scratch: no pretrained behaviour for a small gate
            # to protect, so the tactile tokens enter at full scale
            tactile=TactileConfig(region_hidden_dim=64, temporal_dim=64, temporal_heads=4,
                                  temporal_ff_dim=128, gate_init=1.0),
            head=ActionHeadConfig(
                input_embedding_dim=128, hidden_size=128, num_layers=4, num_heads=4, head_dim=32,
                output_dim=128, backbone_embedding_dim=128, vl_self_attention_layers=0,
                max_state_dim=64, max_action_dim=64, max_seq_len=64, num_embodiments=1,
                embodiment_id=0, dropout=0.0,
                # the simulator benchmark's published results were trained this way: no state
                # dropout, padded steps hidden, every parameter decayed
                state_dropout_prob=0.0, strict_action_padding=True,
                unet=UnetConfig(down_dims=(64, 128, 256), step_embed_dim=64),
            ),
            prediction=PredictionConfig(hidden_dim=128),
            backbone=BackboneConfig(scratch_channels=(16, 32, 64)),
            optim=OptimConfig(decay_norms_and_biases=True),
        )
    raise ConfigError(f"preset: expected one of {list(PRESETS)}, got {name!r}")


def apply_variant(cfg: PolicyConfig, variant: str) -> PolicyConfig:
    """Set the fields that define one of the paper's methods or ablations."""
    _expect("variant", variant, VARIANTS)
    cfg = dataclasses.replace(cfg, variant=variant, prediction=dataclasses.replace(cfg.prediction),
                              head=dataclasses.replace(cfg.head),
                              backbone=dataclasses.replace(cfg.backbone))
    p, paper = cfg.prediction, PredictionConfig()
    cfg.use_tactile = variant != "no_tactile"
    pi05 = cfg.preset == "pi05"
    cfg.head.kind = ("unet_ddpm" if variant == "diffusion_policy"
                     else "pi05_expert" if pi05 else "dit_flow")
    if variant in VARIANT_BACKBONES:
        cfg.backbone.kind = VARIANT_BACKBONES[variant]
    elif cfg.backbone.kind in VARIANT_BACKBONES.values():
        # a pinned encoder does not carry over
        cfg.backbone.kind = "paligemma" if pi05 else BackboneConfig.kind
    if variant in ("no_tactile", "tactile_no_pred", "diffusion_policy"):
        p.lambda_tactile = p.lambda_proprio = p.lambda_visual = 0.0
    elif variant == "tactile_pred":
        p.lambda_tactile = p.lambda_tactile or paper.lambda_tactile
        p.lambda_proprio = p.lambda_visual = 0.0
    else:  # the full method and the three ablations of its predictive design
        p.lambda_tactile = p.lambda_tactile or paper.lambda_tactile
        p.lambda_proprio = p.lambda_proprio or paper.lambda_proprio
        p.lambda_visual = p.lambda_visual or paper.lambda_visual
        p.context = {"multimodal_input_pred": "multimodal_input",
                     "pre_dit_tactile_pred": "pre_dit"}.get(variant, "post_dit")
        p.targets = "delta" if variant == "delta_targets" else "absolute"
    return cfg


def backbone_kind_for(variant: str, default: str) -> str:
    """The backbone a run should override with: the variant's own, if it brings one (the
    from-scratch baseline), else `default` (e.g. a command line's `--backbone`)."""
    return VARIANT_BACKBONES.get(variant, default)


def make_config(preset: str = "gr00t", variant: str = "univlat", **overrides: Any) -> PolicyConfig:
    """A preset with a variant applied; `overrides` set dotted fields, e.g. `head.num_layers=2`."""
    return with_overrides(apply_variant(_preset(preset), variant), overrides)


def with_overrides(cfg: PolicyConfig, overrides: dict[str, Any]) -> PolicyConfig:
    """`cfg` with dotted fields set (`head.num_layers=2`, or `head__num_layers`), validated."""
    data = cfg.to_dict()
    for dotted, value in overrides.items():
        node = data
        *parents, leaf = dotted.replace("__", ".").split(".")
        for key in parents:
            if key not in node or not isinstance(node[key], dict):
                raise ConfigError(f"override {dotted!r}: {key!r} is not a config section")
            node = node[key]
        if leaf not in node:
            raise ConfigError(f"override {dotted!r}: unknown key {leaf!r}; expected one of "
                              f"{sorted(node)}")
        node[leaf] = value
    return PolicyConfig.from_dict(data)
