"""The paper's from-scratch baseline: Diffusion Policy (Chi et al. 2023) on the same
demonstrations and action interface, without a pretrained backbone (variant `diffusion_policy`).

Global conditioning = [image feature of each view (trainable CNN), state MLP, MLP over the
flattened tactile history]; a conditional 1D U-Net denoises the (H, Da) motion-token chunk.
The instruction is ignored (one policy per task). No tactile-anchored predictors, no EMA
teachers. It has the interface of `UniVLaTPolicy` that the trainer, checkpoints and
`ChunkPredictor` use, so training, export, the simulator and the server take it unchanged.

Batch contract: as `model.policy`, except that `images` (B, V, 3, H, W) must be raw frames
(cached `image_features` of a frozen encoder cannot train this encoder) and `instruction` is
not read.
"""

from __future__ import annotations

import torch
from torch import nn

from univlat.config import PolicyConfig
from univlat.model.diffusion_unet import DiffusionUnetHead
from univlat.model.scratch_encoder import ScratchImageEncoder


class TactileHistoryMLP(nn.Module):
    """Tactile history (B, T, F) -> (B, out_dim), flattened over frames as Diffusion Policy
    stacks low-dimensional observations over its observation horizon.

    Frames before an episode's start are copies of its first frame, in the training windows
    and in the deployment's history buffer alike, so no pad mask is needed.
    """

    def __init__(self, history: int, feature_dim: int, out_dim: int) -> None:
        super().__init__()
        self.history, self.feature_dim = history, feature_dim
        self.net = nn.Sequential(nn.Linear(history * feature_dim, out_dim), nn.Mish(),
                                 nn.Linear(out_dim, out_dim))

    def forward(self, tactile: torch.Tensor) -> torch.Tensor:
        if tactile.shape[1:] != (self.history, self.feature_dim):
            raise ValueError(f"tactile: expected shape (B, {self.history}, {self.feature_dim}), "
                             f"got {tuple(tactile.shape)}")
        return self.net(tactile.flatten(1))


class DiffusionPolicy(nn.Module):
    def __init__(self, cfg: PolicyConfig, inference_only: bool = False,
                 backbone: nn.Module | None = None) -> None:
        super().__init__()
        self.cfg = cfg.validate()
        if cfg.head.kind != "unet_ddpm":
            raise ValueError(f"DiffusionPolicy: head.kind must be 'unet_ddpm', got "
                             f"{cfg.head.kind!r}")
        if backbone is not None and not isinstance(backbone, ScratchImageEncoder):
            raise TypeError(f"DiffusionPolicy trains its own image encoder; got a "
                            f"{type(backbone).__name__} backbone")
        self.inference_only = inference_only  # nothing here is training-only
        u = cfg.head.unet
        self.backbone = backbone or ScratchImageEncoder(cfg.backbone)
        self.state_encoder = nn.Sequential(nn.Linear(cfg.state_dim, u.state_cond_dim), nn.Mish(),
                                           nn.Linear(u.state_cond_dim, u.state_cond_dim))
        self.tactile = (TactileHistoryMLP(cfg.tactile.history, cfg.tactile.feature_dim,
                                          u.tactile_cond_dim) if cfg.use_tactile else None)
        cond_dim = (self.backbone.output_dim + u.state_cond_dim
                    + (u.tactile_cond_dim if cfg.use_tactile else 0))
        self.action_head = DiffusionUnetHead(u, cfg.action_dim, cond_dim)
        self.tactile_aux = None  # no predictors, no teachers

    @property
    def device(self) -> torch.device:
        return self.action_head.alphas_cumprod.device

    # -- inputs ----------------------------------------------------------------------------------
    def required_keys(self, training: bool) -> list[str]:
        keys = ["state", "images"]
        if self.tactile is not None:
            keys.append("tactile")
        return [*keys, "action"] if training else keys

    def _check_batch(self, batch: dict, training: bool) -> None:
        if "images" not in batch and "image_features" in batch:
            raise KeyError("batch: variant 'diffusion_policy' trains its image encoder and needs "
                           "raw 'images' (B, V, 3, H, W), got cached 'image_features'; build the "
                           "inputs with backbone.kind='scratch' so frames are kept")
        missing = [k for k in self.required_keys(training) if k not in batch]
        if missing:
            raise KeyError(f"batch: variant {self.cfg.variant!r} needs {missing}; got keys "
                           f"{sorted(batch)} (see univlat.model.diffusion_policy)")
        for key in ("state", "tactile"):
            if key in batch and not bool(torch.isfinite(batch[key]).all()):
                raise ValueError(f"batch[{key!r}]: contains NaN or Inf")
        if batch["state"].shape[-1] != self.cfg.state_dim:
            raise ValueError(f"state: expected last dimension {self.cfg.state_dim}, got shape "
                             f"{tuple(batch['state'].shape)}")

    def _condition(self, batch: dict) -> torch.Tensor:
        """Global conditioning (B, V*Dv + Ds' + Dt') of the current observation."""
        device = self.device
        mask = batch.get("image_mask")
        parts = [self.backbone(batch["images"], None if mask is None else mask.bool()),
                 self.state_encoder(batch["state"].to(device).float())]
        if self.tactile is not None:
            parts.append(self.tactile(batch["tactile"].to(device).float()))
        return torch.cat(parts, dim=-1)

    def _action_masks(self, batch: dict, B: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, H) valid steps (padded ones do not count) and (B, Da) valid action dimensions."""
        H, Da = self.cfg.head.action_horizon, self.cfg.action_dim
        step = torch.ones(B, H, dtype=torch.bool, device=self.device)
        if "action_is_pad" in batch:
            step = ~batch["action_is_pad"].to(self.device).bool()
        dim = torch.ones(B, Da, dtype=torch.bool, device=self.device)
        if "action_dim_mask" in batch:
            dim = batch["action_dim_mask"].to(self.device).bool()
        return step, dim

    # -- training --------------------------------------------------------------------------------
    def forward(self, batch: dict, monitors: bool = False) -> dict[str, torch.Tensor]:
        """`loss` = `loss_action` = the masked epsilon MSE (another scale than the flow head's
        velocity MSE); `monitors` is accepted for the trainer and adds nothing."""
        self._check_batch(batch, training=True)
        H, Da = self.cfg.head.action_horizon, self.cfg.action_dim
        action = batch["action"].to(self.device).float()
        if action.shape[1:] != (H, Da):
            raise ValueError(f"action: expected shape (B, {H}, {Da}), got {tuple(action.shape)}")
        step, dim = self._action_masks(batch, action.shape[0])
        # invalid dimensions become zeros (as the flow head pads them); padded steps keep the
        # episode's last action, as Diffusion Policy pads, and are left out of the loss
        action = action * dim[:, None, :]
        mask = (step[:, :, None] & dim[:, None, :]).float()  # (B, H, Da)
        loss = self.action_head.loss(action, self._condition(batch), mask)
        return {"loss_action": loss, "loss": loss}

    @torch.no_grad()
    def update_teachers(self) -> None:
        """No EMA teachers in this variant."""

    @torch.no_grad()
    def reset_teachers(self) -> None:
        """No EMA teachers in this variant."""

    @torch.no_grad()
    def teacher_distances(self) -> dict[str, torch.Tensor]:
        return {}

    # -- deployment ------------------------------------------------------------------------------
    @torch.no_grad()
    def predict_chunk(self, batch: dict, num_steps: int | None = None,
                      generator: torch.Generator | None = None,
                      inpaint: tuple[torch.Tensor, torch.Tensor] | None = None,
                      max_guidance: float = 5.0) -> torch.Tensor:
        """DDIM from noise: normalised actions (B, H, action_dim), unclipped.

        Real-time chunking (`inpaint`) is the flow head's guidance and is not defined here."""
        if inpaint is not None:
            raise ValueError("inpaint (real-time chunking) is not supported by the "
                             "diffusion_policy variant (head.kind='unet_ddpm'); request chunks "
                             "without it")
        self._check_batch(batch, training=False)
        cond = self._condition(batch)
        return self.action_head.sample(cond, self.cfg.head.action_horizon, self.cfg.action_dim,
                                       steps=num_steps, generator=generator)

    def trainable_parameters(self) -> list[nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad]

    def checkpoint_state_dict(self, inference_only: bool = False) -> dict[str, torch.Tensor]:
        """Every weight: nothing is frozen or pretrained, nothing is training-only."""
        return dict(self.state_dict())
