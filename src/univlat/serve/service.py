"""One served checkpoint: validate a request, predict a chunk, report timing.

Transport-agnostic (the websocket and the ZeroMQ servers both call it). Inference is
serialised by a lock, so any number of connections share one model safely.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from univlat.model.inference import ChunkPredictor
from univlat.model.rtc import prefix_weights
from univlat.serve.schema import DEFAULT_VIEWS, ObservationSpec, parse_observation, parse_rtc

log = logging.getLogger(__name__)
PROTOCOL = "univlat-policy/1"


class UnsafeOutputError(RuntimeError):
    """The model's output failed the server's own check (non-finite); it was not sent."""


def internal_error_message(err: BaseException) -> str:
    """What a client is told about a server bug: its kind, never a traceback or a path (the
    traceback goes to the server log)."""
    return (f"internal server error ({type(err).__name__}) while serving the request; the "
            "details are in the server log")


class PolicyService:
    def __init__(self, predictor: ChunkPredictor, views: tuple[str, ...] | None = None,
                 seed: int = 0, name: str = "", max_staleness_s: float = 0.06) -> None:
        """`views`: the camera keys, in the trained order (default: a GR00T checkpoint's
        modality config, else ego_view_left / ego_view_right)."""
        self.predictor = predictor
        self.name = name
        self.gr00t = getattr(predictor.policy, "gr00t", None)  # a GR00T N1.7 checkpoint's assets
        if views is None:  # a pretrained base names its cameras (and their order)
            keys = self.gr00t.modality("video").get("modality_keys") if self.gr00t else None
            keys = keys or getattr(predictor.policy, "camera_views", None)
            views = tuple(keys) if keys else DEFAULT_VIEWS
        cfg = predictor.policy.cfg
        self.skin = predictor.tactile_preprocessor if predictor.policy.tactile else None
        if predictor.policy.tactile is not None and self.skin is None:
            raise ValueError("checkpoint has a tactile pathway but no saved skin preprocessing "
                             "(normalization.json extras 'tactile_preprocessor')")
        devices = ({d.name: d.channels for d in self.skin.layout.devices} if self.skin else {})
        self.spec = ObservationSpec(state_dim=cfg.state_dim, views=tuple(views),
                                    history=cfg.tactile.history if self.skin else 0,
                                    devices=devices, max_staleness_s=max_staleness_s)
        self.horizon, self.action_dim = cfg.head.action_horizon, cfg.action_dim
        self.seed = seed
        self._lock = threading.Lock()
        self._generator = torch.Generator().manual_seed(seed)
        self.requests = 0

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str = "cpu", warmup: bool = True,
                        **kwargs: Any) -> PolicyService:
        service = cls(ChunkPredictor.from_checkpoint(path, device=device), name=str(path),
                      **kwargs)
        if warmup:
            service.warmup()
        return service

    def warmup(self) -> float:
        """One prediction on a blank observation, so the robot's first chunk is not the one
        that pays for lazy initialisation; returns its seconds."""
        obs: dict[str, Any] = {"instruction": "warm up",
                               "state": np.zeros(self.spec.state_dim, np.float32),
                               "images": np.zeros((len(self.spec.views), 64, 64, 3), np.uint8)}
        if self.skin is not None:
            obs["tactile"] = np.zeros((self.spec.history, self.skin.feature_dim), np.float32)
        t0 = time.perf_counter()
        with self._lock:
            self.predictor.predict([obs], generator=torch.Generator().manual_seed(0))
        return time.perf_counter() - t0

    def metadata(self) -> dict[str, Any]:
        cfg = self.predictor.policy.cfg
        return {"protocol": PROTOCOL, "checkpoint": self.name, "variant": cfg.variant,
                "action_horizon": self.horizon, "action_dim": self.action_dim,
                "control_hz": 50, "action_key": "actions", "action_space": "motion_token",
                "observation": self.spec.describe(),
                "tactile_devices": self.spec.devices, "tactile_history": self.spec.history,
                "supports_rtc": True}

    def reset(self) -> None:
        """Start of an episode: restart the sampling noise stream."""
        with self._lock:
            self._generator = torch.Generator().manual_seed(self.seed)

    def infer(self, request: Any) -> dict[str, Any]:
        """Request map -> {"actions": (H, A) float32, "policy_timing": {...}}.

        Raises SchemaError for a request that does not match the policy."""
        t0 = time.perf_counter()
        obs = parse_observation(request, self.spec, self.skin)
        rtc = parse_rtc(request, self.horizon, self.action_dim, self.spec.action_limit)
        inpaint = None
        if rtc is not None:
            prev, delay, execute = rtc
            inpaint = (prev[None], prefix_weights(self.horizon, delay, execute).numpy()[None])
        t1 = time.perf_counter()
        with self._lock:
            actions = self.predictor.predict([obs], generator=self._generator,
                                             inpaint=inpaint)[0]
            self.requests += 1
        t2 = time.perf_counter()
        actions = np.ascontiguousarray(actions, dtype=np.float32)
        bad = ~np.isfinite(actions)
        if bad.any():
            log.error("the policy produced %d non-finite action values; refusing to send them",
                      int(bad.sum()))
            raise UnsafeOutputError(f"the policy produced {int(bad.sum())} non-finite action "
                                    f"values of {actions.size} for this observation; nothing "
                                    "was sent (check the inputs against the training data)")
        return {"actions": actions,
                "policy_timing": {"preprocess_ms": (t1 - t0) * 1e3,
                                  "infer_ms": (t2 - t1) * 1e3}}
