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

Plausible ranges (`ObservationSpec`; a value outside is refused with an error naming the key,
because a finite but absurd input, 3e38 say, drives the network to NaN):

    observation.state               |x| <= 1e3   (rad, rad/s, m, m/s, a unit gravity vector)
    observation.tactile.*, baseline 0 .. 65535   (raw 8- or 16-bit ADC counts)
    rtc.prev_actions                |x| <= 100   (the action's own units; tokens live in [-1, 1))
    every timestamp                 a finite scalar, in seconds
"""

from __future__ import annotations

import numbers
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
    state_limit: float = 1e3  # |state| beyond this is a unit or encoding error
    counts_range: tuple[float, float] = (0.0, 65535.0)  # raw skin counts and their baseline
    action_limit: float = 100.0  # |rtc.prev_actions|
    max_prompt_chars: int = 2000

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


def _finite(key: str, value: np.ndarray, lo: float = -np.inf, hi: float = np.inf
            ) -> np.ndarray:
    """float32 values, all finite and in [lo, hi] (checked before the cast, so a float64
    beyond float32's range is reported as what it is)."""
    wide = value.astype(np.float64)  # compare in float64: float16 cannot hold 65535
    if not np.all(np.isfinite(wide)):
        where = tuple(int(i) for i in np.argwhere(~np.isfinite(wide))[0])
        raise SchemaError(f"{key}: contains NaN or Inf ({wide[where]} at index "
                          f"{list(where)})")
    outside = (wide < lo) | (wide > hi)
    if np.any(outside):
        where = tuple(int(i) for i in np.argwhere(outside)[0])
        raise SchemaError(f"{key}: value {float(wide[where]):.6g} at index {list(where)} is "
                          f"outside the plausible range [{lo:g}, {hi:g}]")
    return value.astype(np.float32)


def timestamp(value: Any, key: str) -> float:
    """A finite scalar number of seconds, else SchemaError (NaN or -inf would silently skip
    the staleness check)."""
    if isinstance(value, np.ndarray):
        if value.ndim != 0:
            raise SchemaError(f"{key}: expected a finite scalar (seconds), got an array of "
                              f"shape {value.shape}")
        value = value[()]
    if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Real):
        raise SchemaError(f"{key}: expected a finite scalar (seconds), got "
                          f"{type(value).__name__} {value!r:.40}")
    seconds = float(value)
    if not np.isfinite(seconds):
        raise SchemaError(f"{key}: expected a finite scalar (seconds), got {seconds}")
    return seconds


def parse_observation(obs: Any, spec: ObservationSpec,
                      skin: TactilePreprocessor | None) -> dict[str, Any]:
    """Request map -> the ChunkPredictor's observation (instruction, state, images, tactile)."""
    if not isinstance(obs, dict):
        raise SchemaError(f"observation: expected a map, got {type(obs).__name__}")
    prompt = obs.get(PROMPT)
    if not isinstance(prompt, str) or not prompt.strip():
        raise SchemaError(f"{PROMPT}: expected a non-empty instruction string, got "
                          f"{prompt!r:.60}")
    if len(prompt) > spec.max_prompt_chars:
        raise SchemaError(f"{PROMPT}: expected at most {spec.max_prompt_chars} characters, got "
                          f"{len(prompt)}")
    state = _array(obs, STATE)
    _shape(STATE, state, (spec.state_dim,))
    out: dict[str, Any] = {"instruction": prompt,
                           "state": _finite(STATE, state, -spec.state_limit, spec.state_limit)}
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
    stamp = timestamp(obs[TIMESTAMP], TIMESTAMP) if TIMESTAMP in obs else None
    if spec.history:
        out["tactile"] = _tactile(obs, spec, skin, stamp)
    return out


def parse_rtc(obs: dict, horizon: int, action_dim: int, action_limit: float = 100.0
              ) -> tuple[np.ndarray, int, int] | None:
    """(previous actions (H, A), delay steps, execute steps) when the request asks for RTC."""
    prev = _array(obs, RTC_PREV, required=False)
    if prev is None:
        return None
    _shape(RTC_PREV, prev, (horizon, action_dim))
    prev = _finite(RTC_PREV, prev, -action_limit, action_limit)
    steps = []
    for key, default in ((RTC_DELAY, 0), (RTC_EXECUTE, 0)):
        value = obs.get(key, default)
        if isinstance(value, np.ndarray) and value.ndim == 0:
            value = value[()]
        if (isinstance(value, bool | np.bool_) or not isinstance(value, int | np.integer)
                or not 0 <= int(value) <= horizon):
            raise SchemaError(f"{key}: expected an integer in 0..{horizon}, got {value!r}")
        steps.append(int(value))
    if steps[0] + steps[1] > horizon:
        raise SchemaError(f"{RTC_DELAY} + {RTC_EXECUTE}: expected at most {horizon}, got "
                          f"{steps[0]} + {steps[1]}")
    return prev, steps[0], steps[1]


def _tactile(obs: dict, spec: ObservationSpec, skin: TactilePreprocessor,
             stamp: float | None) -> np.ndarray:
    """Raw device frames -> (T, F) features through the checkpoint's preprocessing."""
    lo, hi = spec.counts_range
    frames, baseline = {}, {}
    for dev, channels in spec.devices.items():
        raw = _array(obs, TACTILE + dev)
        _shape(TACTILE + dev, raw, (spec.history, channels))
        frames[dev] = _finite(TACTILE + dev, raw, lo, hi)
        times = _array(obs, TACTILE_TIMES + dev)
        _shape(TACTILE_TIMES + dev, times, (spec.history,))
        times = times.astype(np.float64)
        if not np.all(np.isfinite(times)) or np.any(np.diff(times) < 0):
            raise SchemaError(f"{TACTILE_TIMES + dev}: expected finite, non-decreasing times, "
                              f"got {times.tolist()}")
        # a held sample (the latest at or before its grid time, as the dataset resampling
        # holds them) may be up to the staleness limit older than its grid time
        limit = spec.max_staleness_s
        span = times[-1] - times[0]
        if span > (spec.history - 1) * GRID_DT + limit + 1e-9:
            raise SchemaError(f"{TACTILE_TIMES + dev}: {spec.history} frames span {span:.3f} s; "
                              f"expected the last {(spec.history - 1) * GRID_DT:.2f} s on the "
                              f"50 Hz grid, each frame at most {limit * 1e3:.0f} ms older than "
                              "its grid time")
        if stamp is not None:
            age = stamp - times[-1]
            if age > limit:
                raise SchemaError(f"{TACTILE + dev}: newest sample is {age * 1e3:.0f} ms older "
                                  f"than the observation (limit {limit * 1e3:.0f} ms): is the "
                                  "skin stream running?")
            lag = stamp - GRID_DT * np.arange(spec.history - 1, -1, -1) - times
            k = int(np.argmax(lag))
            if lag[k] > limit + 1e-9:
                raise SchemaError(f"{TACTILE_TIMES + dev}: frame {k} is {lag[k] * 1e3:.0f} ms "
                                  f"older than its 50 Hz grid time (limit {limit * 1e3:.0f} ms)")
        base = _array(obs, TACTILE_BASELINE + dev, required=False)
        if base is not None:
            _shape(TACTILE_BASELINE + dev, base, (channels,))
            baseline[dev] = _finite(TACTILE_BASELINE + dev, base, lo, hi)
        elif dev in skin.baseline:
            baseline[dev] = skin.baseline[dev]
        else:
            raise SchemaError(f"{TACTILE_BASELINE + dev}: missing, and the checkpoint has no "
                              "saved calibration for this device; send the counts at rest")
    return np.asarray(skin(frames, baseline), np.float32)
