"""`UniVLaTPolicy` for LeRobot's loops: a thin adapter over univlat's policies.

- The base checkpoint (GR00T N1.7 or pi0.5) is loaded whole at construction; `model.safetensors`
  then holds everything but the frozen VLM (the tactile pathway, the trained head or expert,
  the predictors and their EMA teachers) and the fitted skin scale, so a saved policy needs its
  base directory again (`policy.base`) and stays small.
- `forward` maps LeRobot's batch to univlat's (`univlat.model.lerobot_adapter`) and returns the
  action loss plus the weighted latent losses; `update` steps the EMA teachers after each
  optimiser step, as LeRobot's trainer calls it.
- `select_action` plays `n_action_steps` tokens of each predicted chunk; the skin history and
  the online baseline restart at `reset`.
"""

from __future__ import annotations

import logging
import os
from collections import deque
from pathlib import Path

import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from safetensors.torch import load_file, save_file
from torch import Tensor

from univlat.data.skin_fit import fit_skin
from univlat.model.lerobot_adapter import IMAGE_PREFIX, LeRobotBatches
from univlat.model.policy import AUX_PREFIX
from univlat.tactile.layout import load_layout
from univlat.tactile.preprocess import TactilePreprocessor
from univlat.train.base import base_kind, base_views, load_base_policy
from univlat.train.trainer import parameter_groups

from .configuration_univlat import UniVLaTConfig

log = logging.getLogger(__name__)
WEIGHTS = "model.safetensors"


def _check_views(base: str, views: tuple[str, ...], embodiment: str) -> None:
    """A GR00T base names the cameras it reads; the dataset must give those, in that order."""
    wanted = base_views(base, base_kind(base), embodiment)
    if wanted is not None and tuple(wanted) != views:
        raise ValueError(f"policy.base {base}: reads cameras {list(wanted)} in this order; the "
                         f"inputs give {list(views)} (LeRobot's --rename_map renames them)")


class UniVLaTPolicy(PreTrainedPolicy):
    config_class = UniVLaTConfig
    name = "univlat"

    def __init__(self, config: UniVLaTConfig, dataset_stats: dict | None = None,
                 dataset_meta=None, **kwargs) -> None:
        super().__init__(config)
        config.validate_features()
        config.policy_config  # noqa: B018 - a missing or unknown base fails here, by name
        base = str(Path(config.base).expanduser())
        views = tuple(k.removeprefix(IMAGE_PREFIX) for k in config.image_features)
        _check_views(base, views, config.embodiment)
        layout = load_layout(config.layout)
        state_dim = config.robot_state_feature.shape[0]
        action_dim = config.action_feature.shape[0]
        overrides = {"optim.seed": config.seed}
        if config.num_inference_steps is not None:
            overrides["head.num_inference_steps"] = config.num_inference_steps
        self.model = load_base_policy(base, config.variant, layout, views, overrides,
                                      config.embodiment, state_dim=state_dim,
                                      action_dim=action_dim, device="cpu")
        cfg = self.model.cfg
        self.register_buffer("region_scale", torch.ones(len(layout.regions)))
        if dataset_meta is not None and not config.pretrained_path and cfg.use_tactile:
            fit = fit_skin(dataset_meta.root, layout, config.deadband, config.baseline_frames)
            self.region_scale.copy_(torch.from_numpy(fit.region_scale))
        skin = TactilePreprocessor(layout, config.deadband) if cfg.use_tactile else None
        self.batches = LeRobotBatches(
            views, skin, config.history, config.futures,
            "visual" in cfg.prediction.modalities, config.baseline_frames,
            state_dropout_prob=cfg.head.state_dropout_prob)
        self.reset()

    # -- LeRobot's interface -------------------------------------------------------------------
    def _skin_ready(self) -> None:
        if self.batches.skin is not None:
            self.batches.skin.region_scale = self.region_scale.detach().cpu().numpy()

    def get_optim_params(self) -> list[dict]:
        decay = self.config.get_optimizer_preset().weight_decay
        return parameter_groups(self.model, decay,
                                self.model.cfg.optim.decay_norms_and_biases)

    def reset(self) -> None:
        self._queue: deque[Tensor] = deque(maxlen=self.config.n_action_steps)
        self.batches.reset()

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean"
                ) -> tuple[Tensor, dict]:
        if reduction != "mean":
            raise ValueError(f"univlat: reduction={reduction!r}; the flow and latent losses "
                             "are means over valid steps and dimensions")
        self._skin_ready()
        ours = self.batches.training_batch(batch, self.model.backbone)
        losses = self.model(ours)
        info = {k: float(v.detach()) for k, v in losses.items() if k != "loss"}
        return losses["loss"], info

    @torch.no_grad()
    def update(self) -> None:
        """After each optimiser step: the EMA teachers follow their online encoders."""
        self.model.update_teachers()

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """(B, 40, Da) normalised tokens for one observation (advances the skin history)."""
        self._skin_ready()
        ours = self.batches.step_batch(batch)
        return self.model.predict_chunk(ours, generator=kwargs.get("generator"))

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """(B, Da): the next token; a new chunk every `n_action_steps` steps. The skin is read
        every step, so the history the next chunk sees is the last frames, not stale ones."""
        if self._queue:
            self._skin_ready()
            self.batches.step_batch(batch)
            return self._queue.popleft()
        chunk = self.predict_action_chunk(batch, **kwargs)
        self._queue.extend(chunk[:, : self.config.n_action_steps].transpose(0, 1))
        return self._queue.popleft()

    # -- saving: everything but the frozen VLM -------------------------------------------------
    def _own_state(self) -> dict[str, Tensor]:
        """What training changes: the frozen VLM (its parameters that need no gradient, and its
        buffers) comes from `policy.base` again."""
        backbone = self.model.backbone
        frozen = {f"backbone.{n}" for n, p in backbone.named_parameters(remove_duplicate=False)
                  if not p.requires_grad}
        frozen |= {f"backbone.{n}" for n, _ in backbone.named_buffers(remove_duplicate=False)}
        own = {f"model.{k}": v for k, v in self.model.checkpoint_state_dict().items()
               if k not in frozen}
        own["region_scale"] = self.region_scale
        # stored apart: tied or shared tensors are refused by safetensors
        return {k: v.detach().to("cpu").contiguous().clone() for k, v in own.items()}

    def _save_pretrained(self, save_directory: Path, state_dict: dict | None = None) -> None:
        self.config._save_pretrained(save_directory)
        tmp = Path(save_directory) / f".{WEIGHTS}.tmp{os.getpid()}"
        save_file(self._own_state(), str(tmp), metadata={"format": "pt",
                                                         "univlat_variant": self.config.variant})
        os.replace(tmp, Path(save_directory) / WEIGHTS)  # never a half-written file

    @classmethod
    def _load_as_safetensor(cls, model: UniVLaTPolicy, model_file: str, map_location: str,
                            strict: bool) -> UniVLaTPolicy:
        stored = load_file(model_file)
        expected = set(model._own_state())
        unexpected = sorted(set(stored) - expected)
        missing = sorted(expected - set(stored))
        missing_aux = [k for k in missing if k.startswith(f"model.{AUX_PREFIX}")]
        if unexpected or (set(missing) - set(missing_aux)):
            raise ValueError(f"{model_file}: not this policy's weights (variant "
                             f"{model.config.variant!r}, base {model.config.base}): "
                             f"{len(unexpected)} unexpected, e.g. {unexpected[:3]}; "
                             f"{len(missing)} missing, e.g. {missing[:3]}")
        model.load_state_dict(stored, strict=False)
        model._skin_ready()
        log.info("univlat: %d tensors loaded from %s (the frozen VLM from %s)", len(stored),
                 model_file, model.config.base)
        return model
