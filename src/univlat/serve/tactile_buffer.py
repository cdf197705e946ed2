"""Rolling skin buffer on the robot side: 100 Hz device frames -> the 4-frame 50 Hz history.

Frames are stamped on arrival with the loop's clock, so their age can be compared with the
observation time. A window for observation time t picks, per device, the latest sample at or
before each grid time t - (T - 1 - k) / 50 (the same latest-sample rule the dataset
resampling uses). The first `calibration_frames` of each device, taken while the robot stands
untouched, give the baseline sent with every request.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from univlat.tactile.preprocess import estimate_baseline, latest_sample_index


class TactileBufferError(RuntimeError):
    pass


class TactileBuffer:
    def __init__(self, devices: dict[str, int], history: int = 4, grid_hz: float = 50.0,
                 capacity: int = 64, calibration_frames: int = 20) -> None:
        self.devices, self.history, self.grid_dt = dict(devices), history, 1.0 / grid_hz
        self.calibration_frames = calibration_frames
        self._frames = {d: deque(maxlen=capacity) for d in devices}
        self._times = {d: deque(maxlen=capacity) for d in devices}
        self._calibration: dict[str, list[np.ndarray]] = {d: [] for d in devices}
        self.baseline: dict[str, np.ndarray] = {}

    def push(self, device: str, counts: np.ndarray, t: float) -> None:
        if device not in self.devices:
            raise TactileBufferError(f"skin frame from unknown device {device!r}; expected one "
                                     f"of {sorted(self.devices)}")
        counts = np.asarray(counts)
        if counts.shape != (self.devices[device],):
            raise TactileBufferError(f"skin device {device!r}: expected "
                                     f"{self.devices[device]} channels, got {counts.shape}")
        if self._times[device] and t < self._times[device][-1]:
            t = self._times[device][-1]  # clocks never run backwards in the buffer
        self._frames[device].append(counts.copy())
        self._times[device].append(float(t))
        if device not in self.baseline:
            cal = self._calibration[device]
            cal.append(counts.astype(np.float32))
            if len(cal) >= self.calibration_frames:
                self.baseline[device] = estimate_baseline(np.stack(cal), len(cal))

    @property
    def calibrated(self) -> bool:
        return len(self.baseline) == len(self.devices)

    def ready(self) -> bool:
        return self.calibrated and all(self._times[d] for d in self.devices)

    def window(self, t: float) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """({device: (T, C) counts}, {device: (T,) sample times}) for observation time t."""
        grid = t - self.grid_dt * np.arange(self.history - 1, -1, -1)
        frames, times = {}, {}
        for d in self.devices:
            if not self._times[d]:
                raise TactileBufferError(f"no skin frame received yet from device {d!r}")
            stamps = np.fromiter(self._times[d], np.float64)
            idx, _ = latest_sample_index(stamps, grid)  # before the first sample: the first
            stored = list(self._frames[d])
            frames[d] = np.stack([stored[i] for i in idx])
            times[d] = stamps[idx]
        return frames, times
