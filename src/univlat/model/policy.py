"""The Uni-VLaT policy: frozen VL backbone + tactile pathway + DiT flow-matching head, and (in
training only) tactile-anchored future-latent prediction.

Batch contract (one dict; tensors batch-first, already normalised; B = batch, K = futures):
    instruction        list[str] (B)
    images             (B, V, 3, H, W) uint8/float, or image_features (B, V, P, D) cached
    image_mask         (B, V) bool, optional
    state              (B, Ds)
    tactile            (B, T=4, F)            preprocessed region features, frames t-3..t
    tactile_history_is_pad (B, T) bool, optional (frames before the episode start)
    action             (B, H=40, Da)          training only
    action_is_pad      (B, H) bool            padded steps excluded from the loss
    action_dim_mask    (B, Da) bool, optional valid action dimensions
    tactile_future     (B, K, F), state_future (B, K, Ds)
    visual_future_latent (B, K, Dv) cached, or images_future (B, K, V, 3, H, W)
    future_is_pad      (B, K) bool            padded futures excluded from every latent loss
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from univlat.config import ConfigError, PolicyConfig
from univlat.model.action_head import FlowMatchingActionHead
from univlat.model.backbone import BackboneOutput, VisionLanguageBackbone, build_backbone
from univlat.model.diffusion_policy import DiffusionPolicy
from univlat.model.predictive import (
    EMATeacher,
    FuturePredictors,
    collapse_monitors,
    latent_loss,
)
from univlat.model.rtc import guided_velocity
from univlat.model.tactile import TactilePathway

#: prefix of every module used only for training-time prediction (dropped at deployment)
AUX_PREFIX = "tactile_aux."


class TactileAux(nn.Module):
    """Training-only modules: the future-latent predictors and the EMA teachers (of the online
    tactile spatial encoder and of the online proprio encoder)."""

    def __init__(self, cfg: PolicyConfig, context_dim: int, tactile_spatial: nn.Module | None,
                 state_encoder: nn.Module | None, visual_dim: int) -> None:
        super().__init__()
        p, W = cfg.prediction, cfg.token_width
        dims = {"tactile": W, "proprio": W, "visual": visual_dim}
        self.predictors = FuturePredictors(p, context_dim, {m: dims[m] for m in p.modalities})
        if "tactile" in p.modalities:
            assert tactile_spatial is not None
            self.tactile_target = EMATeacher(tactile_spatial)
        if "proprio" in p.modalities:
            assert state_encoder is not None
            self.state_target = EMATeacher(state_encoder)


class TactileAnchoredPrediction:
    """What both policies (the DiT's and pi0.5's) share: the batch contract, the action masks,
    the future-latent targets and losses, the EMA teachers, the checkpoint state.

    A policy provides `cfg`, `backbone`, `tactile`, `tactile_aux`, `_context(pre, out)`, the
    online proprio encoder (`_proprio_online`) and how it encodes states
    (`_proprio_latent(module, states (B, K, Ds), pre)`)."""

    cfg: PolicyConfig
    tactile_aux: TactileAux | None

    def required_keys(self, training: bool) -> list[str]:
        """Batch keys this variant reads ('a|b' = either)."""
        keys = ["state", *self.backbone.input_keys]
        if self.tactile is not None:
            keys.append("tactile")
        if training:
            keys.append("action")
            mods = self.cfg.prediction.modalities if self.tactile_aux is not None else ()
            keys += [{"tactile": "tactile_future", "proprio": "state_future",
                      "visual": "visual_future_latent|images_future"}[m] for m in mods]
        return keys

    def _check_batch(self, batch: dict, training: bool) -> None:
        missing = [k for k in self.required_keys(training)
                   if not any(alt in batch for alt in k.split("|"))]
        if missing:
            raise KeyError(f"batch: variant {self.cfg.variant!r} needs {missing}; got keys "
                           f"{sorted(batch)} (see univlat.model.policy for shapes)")
        for key in ("state", "tactile"):
            if key in batch and not bool(torch.isfinite(batch[key]).all()):
                raise ValueError(f"batch[{key!r}]: contains NaN or Inf")

    def _action_masks(self, batch: dict, B: int, device: torch.device
                      ) -> tuple[torch.Tensor, torch.Tensor]:
        H, Da = self.cfg.head.action_horizon, self.cfg.action_dim
        Dmax = self.cfg.head.max_action_dim
        step_valid = torch.ones(B, H, dtype=torch.bool, device=device)
        if "action_is_pad" in batch:
            step_valid = ~batch["action_is_pad"].to(device).bool()
        dim_valid = torch.zeros(B, Dmax, dtype=torch.bool, device=device)
        dim_valid[:, :Da] = True
        if "action_dim_mask" in batch:
            dim_valid[:, :Da] &= batch["action_dim_mask"].to(device).bool()
        return step_valid, dim_valid

    def _targets(self, batch: dict, pre: dict, device: torch.device) -> dict[str, torch.Tensor]:
        """Stop-gradient targets (B, K, D) per active modality; deltas from t when configured."""
        aux, p = self.tactile_aux, self.cfg.prediction
        targets: dict[str, torch.Tensor] = {}
        delta = p.targets == "delta"
        with torch.no_grad():
            if "tactile" in p.modalities:
                fut = batch["tactile_future"].to(device).float()  # (B, K, F)
                targets["tactile"] = aux.tactile_target(fut).mean(dim=-2)  # mean of 8 tokens
                if delta:
                    now = aux.tactile_target(batch["tactile"][:, -1].to(device).float())
                    targets["tactile"] = targets["tactile"] - now.mean(dim=-2)[:, None]
            if "proprio" in p.modalities:
                fut = batch["state_future"].to(device)
                z = self._proprio_latent(aux.state_target, fut, pre)  # (B, K, W)
                if delta:
                    z = z - self._proprio_latent(aux.state_target, pre["state"][:, None], pre)
                targets["proprio"] = z
            if "visual" in p.modalities:
                z = self._future_visual_latents(batch, device)
                if delta:
                    z = z - pre["vlo"].visual_latent[:, None].float()
                targets["visual"] = z
        return targets

    def _future_visual_latents(self, batch: dict, device: torch.device) -> torch.Tensor:
        if "visual_future_latent" in batch:
            return batch["visual_future_latent"].to(device).float()
        if "images_future" not in batch:
            raise KeyError("batch: visual prediction needs 'visual_future_latent' (B, K, Dv) or "
                           "'images_future' (B, K, V, 3, H, W)")
        imgs = batch["images_future"]
        B, K = imgs.shape[:2]
        feats = self.backbone.encode_images(imgs.flatten(0, 1)).to(device)
        mask = batch.get("image_mask")
        mask = (torch.ones(B, imgs.shape[2], dtype=torch.bool, device=device) if mask is None
                else mask.to(device).bool())
        mask = mask[:, None].expand(B, K, -1).flatten(0, 1)
        return self.backbone.visual_latent(feats, mask).view(B, K, -1)

    def _prediction_losses(self, batch: dict, pre: dict, out: torch.Tensor, monitors: bool):
        device = out.device
        context = self._context(pre, out)
        preds = self.tactile_aux.predictors(context)
        targets = self._targets(batch, pre, device)
        K = self.cfg.prediction.horizon
        valid = torch.ones(context.shape[0], K, dtype=torch.bool, device=device)
        if "future_is_pad" in batch:
            valid = ~batch["future_is_pad"].to(device).bool()
        losses = {m: latent_loss(preds[m].float(), targets[m], valid, self.cfg.prediction.beta)
                  for m in preds}
        mons: dict[str, torch.Tensor] = {}
        if monitors:
            mons.update(collapse_monitors(context.detach(), "monitor/context"))
            for m in preds:
                mons.update(collapse_monitors(targets[m][valid], f"monitor/target_{m}"))
                mons.update(collapse_monitors(preds[m].detach()[valid], f"monitor/pred_{m}"))
        return losses, mons

    def _total_losses(self, action_loss: torch.Tensor, batch: dict, pre: dict,
                      out: torch.Tensor, monitors: bool) -> dict[str, torch.Tensor]:
        """`loss` = the action loss + the weighted latent losses, each also reported alone."""
        losses = {"loss_action": action_loss}
        total = action_loss
        if self.tactile_aux is not None:
            pred_losses, mons = self._prediction_losses(batch, pre, out, monitors)
            for m, parts in pred_losses.items():
                total = total + self.cfg.prediction.weight(m) * parts["total"]
                losses[f"loss_{m}"] = parts["total"]
                losses[f"loss_{m}_cos"] = parts["cos"]
                losses[f"loss_{m}_mag"] = parts["mag"]
            losses.update(mons)
        losses["loss"] = total
        return losses

    def _teachers(self) -> list[tuple[str, EMATeacher, nn.Module]]:
        """(modality, EMA teacher, online encoder it follows) for each teacher built."""
        aux, out = self.tactile_aux, []
        if aux is not None and hasattr(aux, "tactile_target"):
            out.append(("tactile", aux.tactile_target, self.tactile.spatial))
        if aux is not None and hasattr(aux, "state_target"):
            out.append(("proprio", aux.state_target, self._proprio_online))
        return out

    @torch.no_grad()
    def update_teachers(self) -> None:
        """EMA step of the tactile and proprio teachers; call once per optimiser step."""
        for _, teacher, online in self._teachers():
            teacher.update(online, self.cfg.prediction.ema_decay)

    @torch.no_grad()
    def reset_teachers(self) -> None:
        """Make each EMA teacher an exact copy of its online encoder (after loading weights)."""
        for _, teacher, online in self._teachers():
            teacher.module.load_state_dict(online.state_dict())

    @torch.no_grad()
    def teacher_distances(self) -> dict[str, torch.Tensor]:
        return {f"monitor/ema_dist_{m}": teacher.distance(online)
                for m, teacher, online in self._teachers()}

    def trainable_parameters(self) -> list[nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad]

    def checkpoint_state_dict(self, inference_only: bool = False) -> dict[str, torch.Tensor]:
        """Everything but the frozen pretrained encoders (they come from their own packages or
        base checkpoints); without `tactile_aux.` for a deployment export."""
        frozen = tuple(f"backbone.{p}" for p in self.backbone.frozen_prefixes)
        return {k: v for k, v in self.state_dict().items()
                if not k.startswith(frozen) and not (inference_only and k.startswith(AUX_PREFIX))}


class UniVLaTPolicy(TactileAnchoredPrediction, nn.Module):
    def __init__(self, cfg: PolicyConfig, inference_only: bool = False,
                 backbone: VisionLanguageBackbone | None = None,
                 action_head: FlowMatchingActionHead | None = None) -> None:
        """`backbone` and `action_head` may be given already built (and loaded: a released
        checkpoint's); the tactile pathway and the predictors are always built here, and the
        EMA teachers copy the action head's state encoder as it is then."""
        super().__init__()
        self.cfg = cfg.validate()
        if cfg.head.kind != "dit_flow":
            raise ConfigError(f"UniVLaTPolicy is the DiT flow-matching policy; head.kind="
                              f"{cfg.head.kind!r} is built by univlat.model.policy.build_policy")
        self.inference_only = inference_only
        self.backbone = backbone or build_backbone(cfg.backbone, cfg.head.backbone_embedding_dim)
        self.action_head = action_head or FlowMatchingActionHead(cfg.head)
        self.tactile = TactilePathway(cfg.tactile, cfg.head.width) if cfg.use_tactile else None
        self.tactile_aux = None
        if cfg.prediction.modalities and not inference_only:
            W = cfg.head.width
            context_dim = {
                "post_dit": cfg.head.output_dim,
                "pre_dit": W,
                "multimodal_input": ((W if cfg.use_tactile else 0) + W
                                     + cfg.head.backbone_embedding_dim),
            }[cfg.prediction.context]
            self.tactile_aux = TactileAux(
                cfg, context_dim, self.tactile.spatial if self.tactile is not None else None,
                self.action_head.state_encoder, self.backbone.visual_latent_dim)

    # -- the proprio teacher follows the head's (per-embodiment) state encoder -------------------
    @property
    def _proprio_online(self) -> nn.Module:
        return self.action_head.state_encoder

    def _proprio_latent(self, encoder: nn.Module, states: torch.Tensor, pre: dict
                        ) -> torch.Tensor:
        return encoder(self._pad_state(states), pre["emb"])

    # -- inputs ----------------------------------------------------------------------------------
    def _embodiment(self, B: int, device: torch.device) -> torch.Tensor:
        return torch.full((B,), self.cfg.head.embodiment_id, dtype=torch.long, device=device)

    def _pad_state(self, state: torch.Tensor) -> torch.Tensor:
        if state.shape[-1] == self.cfg.head.max_state_dim:  # padded already
            return state.float()
        if state.shape[-1] != self.cfg.state_dim:
            raise ValueError(f"state: expected last dimension {self.cfg.state_dim}, got shape "
                             f"{tuple(state.shape)}")
        return F.pad(state.float(), (0, self.cfg.head.max_state_dim - state.shape[-1]))

    @property
    def device(self) -> torch.device:
        return self.action_head.action_decoder.layer1.W.device

    def _prefix(self, batch: dict, device: torch.device, training: bool = False
                ) -> dict[str, torch.Tensor]:
        """Everything the trunk needs except the noisy actions; computed once per chunk."""
        vlo: BackboneOutput = self.backbone(batch)
        vl = self.action_head.process_vl(vlo.features, vlo.mask)
        state = self._pad_state(batch["state"].to(device))
        B = state.shape[0]
        emb = self._embodiment(B, device)
        state_tok = self.action_head.encode_state(state, emb)  # (B, 1, W)
        if training:
            state_tok = self.action_head.drop_state(state_tok)
        parts = [state_tok]
        tactile_tok = None
        if self.tactile is not None:
            tactile = batch["tactile"].to(device).float()
            hist_pad = batch.get("tactile_history_is_pad")
            valid = None if hist_pad is None else ~hist_pad.to(device).bool()
            tactile_tok = self.tactile(tactile, valid)  # (B, N, W)
            parts.append(tactile_tok.to(state_tok.dtype))
        return {"vlo": vlo, "vl": vl, "state": state, "state_tok": state_tok, "emb": emb,
                "tactile_tok": tactile_tok, "prefix": torch.cat(parts, dim=1)}

    # -- training --------------------------------------------------------------------------------
    def forward(self, batch: dict, monitors: bool = False) -> dict[str, torch.Tensor]:
        """Losses for one batch (`loss` is what to backpropagate); with `monitors`, also
        detached collapse monitors of the context, predictions and targets."""
        self._check_batch(batch, training=True)
        device = self.device
        pre = self._prefix(batch, device, training=True)
        H, Da = self.cfg.head.action_horizon, self.cfg.action_dim
        Dmax = self.cfg.head.max_action_dim
        action = batch["action"].to(device).float()
        if action.shape[1:] != (H, Da):
            raise ValueError(f"action: expected shape (B, {H}, {Da}), got {tuple(action.shape)}")
        B = action.shape[0]
        step_valid, dim_valid = self._action_masks(batch, B, device)  # (B, H), (B, Dmax)
        mask = (step_valid[:, :, None] & dim_valid[:, None, :]).float()  # (B, H, Dmax)
        # invalid dimensions become zeros, as GR00T pads unused dimensions
        action = F.pad(action, (0, Dmax - Da)) * dim_valid[:, None, :]
        # upstream's random-number order: state dropout (in _prefix), noise, then the time
        noise = torch.randn_like(action)
        t = self.action_head.sample_time(B, device)
        x_t = (1 - t[:, None, None]) * noise + t[:, None, None] * action
        velocity, out = self.action_head.run_trunk(
            x_t, self.action_head.time_bucket(t), pre["prefix"], pre["vl"], pre["vlo"].mask,
            pre["vlo"].image_mask, pre["emb"], action_valid=step_valid)
        se = (velocity - (action - noise)) ** 2
        action_loss = (se * mask).sum() / mask.sum().clamp_min(1.0)
        return self._total_losses(action_loss, batch, pre, out, monitors)

    def _context(self, pre: dict, out: torch.Tensor) -> torch.Tensor:
        ctx = self.cfg.prediction.context
        n = self.cfg.tactile.num_tokens if self.tactile is not None else 0
        if ctx == "post_dit":
            return out[:, 1 : 1 + n].mean(dim=1)  # c_t: mean of post-DiT tactile tokens
        if ctx == "pre_dit":
            return pre["tactile_tok"].mean(dim=1)
        vlo = pre["vlo"]
        w = vlo.mask.to(pre["vl"].dtype)[..., None]
        vl_mean = (pre["vl"] * w).sum(1) / w.sum(1).clamp_min(1.0)
        parts = [pre["state_tok"][:, 0], vl_mean]
        if pre["tactile_tok"] is not None:
            parts.insert(0, pre["tactile_tok"].mean(dim=1))
        return torch.cat(parts, dim=-1)

    # -- deployment ------------------------------------------------------------------------------
    @torch.no_grad()
    def predict_chunk(self, batch: dict, num_steps: int | None = None,
                      generator: torch.Generator | None = None,
                      inpaint: tuple[torch.Tensor, torch.Tensor] | None = None,
                      max_guidance: float = 5.0) -> torch.Tensor:
        """Integrate the flow from noise: returns normalised actions (B, H, action_dim).

        `inpaint` = (previous actions (B, H, action_dim) normalised, weights (B, H)) turns on
        real-time chunking guidance (`model.rtc`). Touches only the backbone, tactile pathway
        and action head, never `tactile_aux`.
        """
        self._check_batch(batch, training=False)
        device = self.device
        pre = self._prefix(batch, device)
        B = pre["state"].shape[0]
        H, Dmax = self.cfg.head.action_horizon, self.cfg.head.max_action_dim
        steps = num_steps or self.cfg.head.num_inference_steps
        x = torch.randn(B, H, Dmax, device=device, generator=generator)
        kv_cache: dict = {}  # VL keys/values of every cross-attention block, for this chunk
        Da = self.cfg.action_dim
        if inpaint is not None:
            target = torch.zeros(B, H, Dmax, device=device)
            target[..., :Da] = inpaint[0].to(device)
            weights = inpaint[1].to(device)
            mask = torch.zeros(Dmax, device=device)
            mask[:Da] = 1.0  # padded action dimensions are not guided
        for i in range(steps):
            bucket = self.action_head.inference_bucket(i, steps, B, device)

            def velocity(x_: torch.Tensor, bucket=bucket) -> torch.Tensor:
                v_, _ = self.action_head.run_trunk(x_, bucket, pre["prefix"], pre["vl"],
                                                   pre["vlo"].mask, pre["vlo"].image_mask,
                                                   pre["emb"], kv_cache=kv_cache)
                return v_

            if inpaint is None:
                v = velocity(x)
            else:
                v = guided_velocity(velocity, x, i / steps, target,
                                    weights[..., None] * mask, max_guidance)
            x = x + v / steps
        return x[..., :Da]

#: every policy the trainer, checkpoints and `ChunkPredictor` handle (one interface)
Policy = UniVLaTPolicy | DiffusionPolicy


def build_policy(cfg: PolicyConfig, inference_only: bool = False,
                 backbone: nn.Module | None = None) -> Policy:
    """The policy `cfg.head.kind` names: the DiT flow head (Uni-VLaT and its ablations) or the
    U-Net DDPM of the from-scratch Diffusion Policy baseline."""
    if cfg.head.kind == "unet_ddpm":
        return DiffusionPolicy(cfg, inference_only=inference_only, backbone=backbone)
    return UniVLaTPolicy(cfg, inference_only=inference_only, backbone=backbone)
