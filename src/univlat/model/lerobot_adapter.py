"""LeRobot's batches -> the policy's batch contract (`univlat.model.policy`), for the LeRobot
policy plugin (`plugins/lerobot_policy_univlat`). It imports nothing of LeRobot, so the mapping
is tested where LeRobot is not installed.

Training: LeRobot's dataset reads every observation key at `observation_offsets` (frames
t-3 .. t, then t+1 .. t+K when the variant predicts), so with T offsets:
    observation.state                      (B, T, Ds)  normalised by LeRobot's processor
    observation.tactile.<device>           (B, T, C)   raw counts (not normalised)
    observation.tactile_baseline.<device>  (B, C)      the episode's baseline (our processor step)
    observation.images.<view>              (B, T, 3, H, W) float in [0, 1]
    <key>_is_pad                           (B, T)      offsets outside the episode
    action (B, H, Da), action_is_pad (B, H), task list[str]
Inference (one step of an env or a robot): the same keys without T. The skin baseline comes
with the observation, or is the mean of the frames seen since `reset` (up to
`baseline_frames`, as the training baseline is the mean of an episode's first frames).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

import torch

from univlat.tactile.preprocess import TactilePreprocessor

STATE = "observation.state"
IMAGE_PREFIX = "observation.images."
TACTILE_PREFIX = "observation.tactile."
BASELINE_PREFIX = "observation.tactile_baseline."
ACTION = "action"


def observation_offsets(history: int, futures: int) -> list[int]:
    """Frame offsets every observation key is read at: the history, then the futures."""
    return list(range(1 - history, futures + 1))


def _pad(batch: dict, key: str) -> torch.Tensor | None:
    pad = batch.get(f"{key}_is_pad")
    return None if pad is None else pad.bool()


@torch.no_grad()
def _frame_latents(encode, future: torch.Tensor) -> torch.Tensor:
    """(B, K, V, 3, H, W) float in [0, 1] -> (B, K, D) through a frozen VLM's frame encoder,
    which reads (N, V, H, W, 3) uint8 frames as a dataset stores them."""
    B, K = future.shape[:2]
    frames = (future.float().clamp(0, 1) * 255).round().to(torch.uint8).movedim(-3, -1)
    latents = encode(frames.flatten(0, 1).cpu().numpy())  # (B*K, D)
    return latents.view(B, K, -1).to(future.device)


class LeRobotBatches:
    """Maps one policy's LeRobot batches to its own; holds the inference-time skin state."""

    def __init__(self, views: Sequence[str], skin: TactilePreprocessor | None, history: int,
                 futures: int, visual_futures: bool, baseline_frames: int = 10,
                 state_dropout_prob: float = 0.0) -> None:
        """`views`: camera names in the policy's order; `skin`: None for a variant without touch;
        `futures`: K when the variant predicts
        future latents (0 otherwise); `visual_futures`: it predicts visual ones (future frames
        are then read too)."""
        if history < 1 or futures < 0 or baseline_frames < 1:
            raise ValueError(f"history >= 1, futures >= 0, baseline_frames >= 1; got {history}, "
                             f"{futures}, {baseline_frames}")
        self.views, self.skin = tuple(views), skin
        self.history, self.futures, self.visual_futures = history, futures, visual_futures
        self.baseline_frames, self.state_dropout_prob = baseline_frames, state_dropout_prob
        self.reset()

    @property
    def observation_offsets(self) -> list[int]:
        return observation_offsets(self.history, self.futures)

    @property
    def devices(self) -> tuple[str, ...]:
        return () if self.skin is None else self.skin.layout.device_names

    def _check_time(self, batch: dict, key: str) -> torch.Tensor:
        if key not in batch:
            raise KeyError(f"LeRobot batch: missing {key!r}; got {sorted(batch)}")
        x = batch[key]
        T = len(self.observation_offsets)
        if x.ndim < 3 or x.shape[1] != T:
            raise ValueError(f"{key}: expected (B, {T}, ...) for the observation offsets "
                             f"{self.observation_offsets}, got {tuple(x.shape)}; the dataset "
                             "must be read with the policy's observation_delta_indices")
        return x

    # -- training ----------------------------------------------------------------------------
    def training_batch(self, batch: dict, backbone: object | None = None) -> dict:
        """`backbone`: the policy's; a pretrained VLM's `encode_visual_latents` turns the future
        frames into the visual targets (`visual_future_latent`, as our own loader caches them),
        otherwise they go in as `images_future`."""
        now = self.history - 1
        state = self._check_time(batch, STATE).float()  # (B, T, Ds)
        out: dict = {"instruction": [str(t) for t in batch.get("task", [""] * len(state))],
                     "state": state[:, now].clone()}
        if self.state_dropout_prob > 0:  # GR00T's processor-level state dropout, per sample
            drop = torch.rand(len(state), device=state.device) < self.state_dropout_prob
            out["state"][drop] = 0.0
        feats = None
        if self.skin is not None:
            frames = {d: self._check_time(batch, TACTILE_PREFIX + d) for d in self.devices}
            missing = [BASELINE_PREFIX + d for d in self.devices
                       if BASELINE_PREFIX + d not in batch]
            if missing:
                raise KeyError(f"LeRobot batch: missing {missing}; the plugin's processor "
                               "(univlat_skin_baseline) adds each episode's skin baseline")
            base = {d: batch[BASELINE_PREFIX + d].float()[:, None] for d in self.devices}
            feats = self.skin(frames, base)  # (B, T, F)
            out["tactile"] = feats[:, : now + 1]
            pad = _pad(batch, TACTILE_PREFIX + self.devices[0])
            if pad is not None:
                out["tactile_history_is_pad"] = pad[:, : now + 1]
        images = [self._check_time(batch, IMAGE_PREFIX + v) for v in self.views]
        out["images"] = torch.stack([im[:, now] for im in images], dim=1)  # (B, V, 3, H, W)
        if self.futures:
            out["state_future"] = state[:, now + 1:]
            if feats is not None:
                out["tactile_future"] = feats[:, now + 1:]
            spad = _pad(batch, STATE)
            if spad is not None:
                out["future_is_pad"] = spad[:, now + 1:]
            if self.visual_futures:
                future = torch.stack([im[:, now + 1:] for im in images], dim=2)  # (B,K,V,3,H,W)
                encode = getattr(backbone, "encode_visual_latents", None)
                if encode is None:
                    out["images_future"] = future
                else:
                    out["visual_future_latent"] = _frame_latents(encode, future)
        out[ACTION] = batch[ACTION]
        if "action_is_pad" in batch:
            out["action_is_pad"] = batch["action_is_pad"]
        return out

    # -- inference ---------------------------------------------------------------------------
    def reset(self) -> None:
        """A new episode: the skin is calibrated again and the feature history restarts."""
        self._calibration: dict[str, list[torch.Tensor]] = {d: [] for d in self.devices}
        self._baseline: dict[str, torch.Tensor] | None = None
        self._feature_history: deque[torch.Tensor] = deque(maxlen=self.history)

    def _online_baseline(self, frames: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        if self._baseline is not None:
            return self._baseline
        for d in self.devices:
            self._calibration[d].append(frames[d].float())
        base = {d: torch.stack(f).mean(dim=0) for d, f in self._calibration.items()}
        if len(self._calibration[self.devices[0]]) >= self.baseline_frames:
            self._baseline = base  # calibrated: fixed for the rest of the episode
        return base

    def step_batch(self, batch: dict) -> dict:
        """One observation (no time axis) -> the policy's inference batch; call every step
        (the skin history and calibration advance here)."""
        if STATE not in batch:
            raise KeyError(f"observation: missing {STATE!r}; got {sorted(batch)}")
        state = batch[STATE].float()
        if state.ndim != 2:
            raise ValueError(f"{STATE}: expected (B, Ds) at inference, got {tuple(state.shape)}")
        B = len(state)
        out = {"instruction": [str(t) for t in batch.get("task", [""] * B)], "state": state}
        missing = [IMAGE_PREFIX + v for v in self.views if IMAGE_PREFIX + v not in batch]
        if missing:
            raise KeyError(f"observation: missing cameras {missing}; got {sorted(batch)}")
        out["images"] = torch.stack([batch[IMAGE_PREFIX + v] for v in self.views], dim=1)
        if self.skin is None:
            return out
        if self._feature_history and self._feature_history[-1].shape[0] != B:
            raise ValueError(f"observation: batch of {B}, but this episode began with "
                             f"{self._feature_history[-1].shape[0]}; call reset() first")
        frames = {}
        for d in self.devices:
            key = TACTILE_PREFIX + d
            if key not in batch:
                raise KeyError(f"observation: missing {key!r} (the skin); got {sorted(batch)}")
            frames[d] = batch[key].float()
        given = all(BASELINE_PREFIX + d in batch for d in self.devices)
        base = ({d: batch[BASELINE_PREFIX + d].float() for d in self.devices} if given
                else self._online_baseline(frames))
        feats = self.skin(frames, base)  # (B, F)
        if not self._feature_history:  # the first frame stands in for the frames before it
            self._feature_history.extend([feats] * self.history)
        else:
            self._feature_history.append(feats)
        out["tactile"] = torch.stack(list(self._feature_history), dim=1)  # (B, T, F)
        return out
