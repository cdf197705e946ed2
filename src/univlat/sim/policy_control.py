"""Drive the simulator with a trained policy, as the robot-side loop drives the real G1.

Before the episode's clock starts the skin baseline is calibrated on a short standby of the
robot standing untouched, as the deployment runner does before it sends SONIC `start`. Per
control step: raw skin counts -> the checkpoint's own preprocessing (that baseline, deadband,
pooling, region scale) -> a rolling 4-frame history; every `execute` steps a new chunk is
predicted from the current observation and its first `execute` tokens are played open-loop
(synchronous; latency compensation belongs to the deployment scheduler). Every chunk passes the
deployment's validity check first; a rejected chunk is counted and the current one keeps
playing (the first one rejected: the robot stands).
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from univlat.model.inference import ChunkPredictor
from univlat.serve.validity import ChunkValidator
from univlat.sim.decoder import encode_command
from univlat.sim.env import VIEW_NAMES, G1SkinEnv
from univlat.tactile.preprocess import estimate_baseline


class PolicyController:
    def __init__(self, predictor: ChunkPredictor, execute: int = 16,
                 calibration_steps: int = 10) -> None:
        horizon = predictor.policy.cfg.head.action_horizon
        if not 1 <= execute <= horizon:
            raise ValueError(f"execute: expected 1..{horizon} (the chunk length), got {execute}")
        self.predictor, self.execute, self.calibration_steps = predictor, execute, calibration_steps
        self.uses_tactile = predictor.policy.tactile is not None
        # a checkpoint without a tactile pathway may still carry its dataset's skin preprocessing;
        # it reads no skin, so nothing is calibrated for it
        self.preprocessor = predictor.tactile_preprocessor if self.uses_tactile else None
        if self.uses_tactile and self.preprocessor is None:
            raise ValueError("checkpoint has a tactile pathway but no saved skin preprocessing "
                             "(normalization.json extras 'tactile_preprocessor')")
        self.history_len = predictor.policy.cfg.tactile.history
        self.instruction: str | None = None
        self.validator = ChunkValidator(horizon, predictor.policy.cfg.action_dim)
        # (kind, text) as they happen: chunk boundaries, rejected chunks, held tokens (a viewer)
        self.on_event: Callable[[str, str], None] | None = None

    def reset(self, env: G1SkinEnv, seed: int) -> None:
        self.generator = torch.Generator().manual_seed(seed)
        self.baseline: dict[str, np.ndarray] | None = None
        self.history: deque[np.ndarray] = deque(maxlen=self.history_len)
        self.chunk: np.ndarray | None = None
        self.cursor = 0
        self.instruction = env.task.instruction
        self.inference_seconds: list[float] = []
        self.chunks = self.chunks_rejected = 0
        self.since_request = 0  # steps since the last prediction (0: predict now)
        if self.preprocessor is not None:
            standby = env.standby_skin_frames(self.calibration_steps)
            self.baseline = {d: estimate_baseline(np.stack([f[d] for f in standby]),
                                                  self.calibration_steps)
                             for d in self.preprocessor.layout.device_names}

    def _features(self, obs: dict[str, Any]) -> np.ndarray | None:
        if self.preprocessor is None:
            return None
        frames = {d: obs[f"observation.tactile.{d}"] for d in self.preprocessor.layout.device_names}
        return np.asarray(self.preprocessor(frames, self.baseline), np.float32)

    def __call__(self, env: G1SkinEnv, obs: dict[str, Any]) -> np.ndarray:
        feat = self._features(obs)
        if feat is not None:
            if not self.history:
                self.history.extend([feat] * self.history_len)  # pad like the training windows
            else:
                self.history.append(feat)
        if (self.chunk is None and self.since_request == 0) or self.since_request >= self.execute:
            t0 = time.perf_counter()
            o = {"instruction": self.instruction, "state": obs["observation.state"],
                 "images": np.stack([obs[f"observation.images.{v}"] for v in VIEW_NAMES])}
            if self.uses_tactile:
                o["tactile"] = np.stack(self.history)
            chunk = self.predictor.predict([o], generator=self.generator)[0]
            self.inference_seconds.append(time.perf_counter() - t0)
            self.chunks += 1
            self.since_request = 0
            verdict = self.validator(chunk)
            if verdict.ok:
                self.chunk, self.cursor = chunk, 0
                self._say("chunk", f"chunk {self.chunks}: {self.execute} of {len(chunk)} "
                          f"tokens played ({1e3 * self.inference_seconds[-1]:.0f} ms)")
            else:
                self.chunks_rejected += 1
                self._say("rejected", f"chunk {self.chunks} rejected: {verdict.reason}")
        self.since_request += 1
        if self.chunk is None:  # every chunk so far rejected: stand
            return encode_command()
        if self.cursor == len(self.chunk):
            self._say("held", "chunk ran out: its last token is held")
        token = self.chunk[min(self.cursor, len(self.chunk) - 1)]  # held past the end
        self.cursor += 1
        return token

    def _say(self, kind: str, text: str) -> None:
        if self.on_event is not None:
            self.on_event(kind, text)
