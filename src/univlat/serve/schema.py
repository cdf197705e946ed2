"""The observation a robot sends and the checks the server makes before touching the model.

Request (one msgpack map; arrays via `serve.wire`), keys as in a G1 recording:

    "prompt"                                  str, the task instruction
    "observation.state"                       (46,) float, proprio in the policy's order
    "observation.images.<view>"               (H, W, 3) uint8 for each camera view
    "observation.tactile.<device>"            (T, C) raw counts, oldest first, on the 50 Hz grid
    "observation.tactile_timestamps.<device>" (T,) seconds of those samples (sensor clock)
    "observation.tactile_baseline.<device>"   (C,) counts at rest (optional: the checkpoint's
                                              saved calibration is used when absent)
    "observation.timestamp"                   seconds when the observation was taken (optional;
                                              enables the staleness check of the skin samples;
                                              the skin timestamps must be on the same clock)
    "rtc.prev_actions"                        (H, A) optional: real-time chunking; what the robot
                                              will play from the observation tick on
    "rtc.delay_steps", "rtc.execute_steps"    ints: steps inference will consume (d, kept as
                                              they are), steps of that chunk already played (s)

The server applies the checkpoint's own skin preprocessing (baseline, deadband, gather, sleeve
pooling, region scale) to the raw frames, so the robot never reimplements it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from univlat.tactile.preprocess import TactilePreprocessor

DEFAULT_VIEWS = ("ego_view_left", "ego_view_right")
PROMPT = "prompt"
STATE = "observation.state"
IMAGE = "observation.images."
TACTILE = "observation.tactile."
TACTILE_TIMES = "observation.tactile_timestamps."
TACTILE_BASELINE = "observation.tactile_baseline."
TIMESTAMP = "observation.timestamp"
RTC_PREV = "rtc.prev_actions"
RTC_DELAY = "rtc.delay_steps"
RTC_EXECUTE = "rtc.execute_steps"
GRID_DT = 1.0 / 50


class SchemaError(ValueError):
    """A request that does not match the served policy; the message names key and values."""


@dataclass(frozen=True)
class ObservationSpec:
    state_dim: int
    views: tuple[str, ...]
    history: int  # tactile frames per request (0: the policy takes no touch)
    devices: dict[str, int]  # device -> channels
    max_staleness_s: float = 0.06  # newest skin sample vs. observation time
    max_image_side: int = 4096

    def describe(self) -> dict[str, Any]:
        """What a client needs to build a valid request (sent in the metadata frame)."""
        keys: dict[str, Any] = {PROMPT: "str", STATE: [self.state_dim]}
        keys.update({IMAGE + v: ["H", "W", 3] for v in self.views})
        for d, c in self.devices.items():
            keys[TACTILE + d] = [self.history, c]
            keys[TACTILE_TIMES + d] = [self.history]
            keys[TACTILE_BASELINE + d] = [c]
        return keys


def _array(obs: dict, key: str, required: bool = True) -> np.ndarray | None:
    if key not in obs:
        if required:
            raise SchemaError(f"{key}: missing from the observation; got keys {sorted(obs)}")
        return None
    value = obs[key]
    if not isinstance(value, np.ndarray):
        try:
            value = np.asarray(value)
        except (TypeError, ValueError) as err:
            raise SchemaError(f"{key}: expected an array, got {type(value).__name__}") from err
    if value.dtype.kind not in "biuf":
        raise SchemaError(f"{key}: expected numbers, got dtype {value.dtype}")
    return value


def _shape(key: str, value: np.ndarray, expected: tuple) -> None:
    if value.shape != expected:
        raise SchemaError(f"{key}: expected shape {expected}, got {value.shape}")


def _finite(key: str, value: np.ndarray) -> np.ndarray:
    value = value.astype(np.float32)
    if not np.all(np.isfinite(value)):
        raise SchemaError(f"{key}: contains NaN or Inf")
    return value


def parse_observation(obs: Any, spec: ObservationSpec,
                      skin: TactilePreprocessor | None) -> dict[str, Any]:
    """Request map -> the ChunkPredictor's observation (instruction, state, images, tactile)."""
    if not isinstance(obs, dict):
        raise SchemaError(f"observation: expected a map, got {type(obs).__name__}")
    prompt = obs.get(PROMPT)
    if not isinstance(prompt, str) or not prompt.strip():
        raise SchemaError(f"{PROMPT}: expected a non-empty instruction string, got {prompt!r}")
    state = _array(obs, STATE)
    _shape(STATE, state, (spec.state_dim,))
    out: dict[str, Any] = {"instruction": prompt, "state": _finite(STATE, state)}
    images = []
    for view in spec.views:
        img = _array(obs, IMAGE + view)
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise SchemaError(f"{IMAGE + view}: expected (H, W, 3) uint8, got {img.shape} "
                              f"{img.dtype}")
        if max(img.shape[:2]) > spec.max_image_side or min(img.shape[:2]) < 1:
            raise SchemaError(f"{IMAGE + view}: expected sides in 1..{spec.max_image_side}, got "
                              f"{img.shape[:2]}")
        images.append(img)
    if len({i.shape for i in images}) > 1:
        raise SchemaError(f"images: all views must share one size, got "
                          f"{[i.shape for i in images]}")
    out["images"] = np.stack(images)
    if spec.history:
        out["tactile"] = _tactile(obs, spec, skin)
    return out


def parse_rtc(obs: dict, horizon: int, action_dim: int) -> tuple[np.ndarray, int, int] | None:
    """(previous actions (H, A), delay steps, execute steps) when the request asks for RTC."""
    prev = _array(obs, RTC_PREV, required=False)
    if prev is None:
        return None
    _shape(RTC_PREV, prev, (horizon, action_dim))
    prev = _finite(RTC_PREV, prev)
    steps = []
    for key, default in ((RTC_DELAY, 0), (RTC_EXECUTE, 0)):
        value = obs.get(key, default)
        if not isinstance(value, int | np.integer) or not 0 <= int(value) <= horizon:
            raise SchemaError(f"{key}: expected an integer in 0..{horizon}, got {value!r}")
        steps.append(int(value))
    if steps[0] + steps[1] > horizon:
        raise SchemaError(f"{RTC_DELAY} + {RTC_EXECUTE}: expected at most {horizon}, got "
                          f"{steps[0]} + {steps[1]}")
    return prev, steps[0], steps[1]


def _tactile(obs: dict, spec: ObservationSpec, skin: TactilePreprocessor) -> np.ndarray:
    """Raw device frames -> (T, F) features through the checkpoint's preprocessing."""
    stamp = _array(obs, TIMESTAMP, required=False)
    frames, baseline = {}, {}
    for dev, channels in spec.devices.items():
        raw = _array(obs, TACTILE + dev)
        _shape(TACTILE + dev, raw, (spec.history, channels))
        frames[dev] = _finite(TACTILE + dev, raw)
        times = _array(obs, TACTILE_TIMES + dev)
        _shape(TACTILE_TIMES + dev, times, (spec.history,))
        times = times.astype(np.float64)
        if not np.all(np.isfinite(times)) or np.any(np.diff(times) < 0):
            raise SchemaError(f"{TACTILE_TIMES + dev}: expected finite, non-decreasing times, "
                              f"got {times.tolist()}")
        span = times[-1] - times[0]
        if span > (spec.history + 1) * GRID_DT:
            raise SchemaError(f"{TACTILE_TIMES + dev}: {spec.history} frames span {span:.3f} s; "
                              f"expected the last {(spec.history - 1) * GRID_DT:.2f} s on the "
                              "50 Hz grid")
        if stamp is not None:
            age = float(stamp) - times[-1]
            if age > spec.max_staleness_s:
                raise SchemaError(f"{TACTILE + dev}: newest sample is {age * 1e3:.0f} ms older "
                                  f"than the observation (limit {spec.max_staleness_s * 1e3:.0f} "
                                  "ms): is the skin stream running?")
        base = _array(obs, TACTILE_BASELINE + dev, required=False)
        if base is not None:
            _shape(TACTILE_BASELINE + dev, base, (channels,))
            baseline[dev] = _finite(TACTILE_BASELINE + dev, base)
        elif dev in skin.baseline:
            baseline[dev] = skin.baseline[dev]
        else:
            raise SchemaError(f"{TACTILE_BASELINE + dev}: missing, and the checkpoint has no "
                              "saved calibration for this device; send the counts at rest")
    return np.asarray(skin(frames, baseline), np.float32)
