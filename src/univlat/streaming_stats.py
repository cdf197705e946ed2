"""Per-channel statistics of data seen in parts (episode by episode), in memory that does not
grow with the data: exact min, max, mean and std, and quantiles from a histogram.

The histogram has a fixed number of bins per channel over a range that starts at the first
part's and doubles (merging neighbouring bins) towards a value that falls outside it. The
range ends at most about 4x the data's (when the data keeps growing on alternate sides), so a
quantile is known to within one bin: 4 x (max - min) / bins. With the default 8192 bins that
is 1/2048 of a channel's range, where the exact `np.quantile` would need every value held at
once (100 hours of 46-D state at 50 Hz: 6.6 GB in float64).
"""

from __future__ import annotations

import numpy as np

DEFAULT_BINS = 8192


class StreamingQuantiles:
    """Quantiles of (N, C) parts per channel; `add` as many parts as there are."""

    def __init__(self, channels: int, bins: int = DEFAULT_BINS) -> None:
        if bins < 2 or bins % 2:
            raise ValueError(f"bins: expected an even number >= 2, got {bins}")
        self.channels, self.bins = channels, bins
        self.counts = np.zeros((channels, bins), np.int64)
        self.lo = np.zeros(channels)  # left edge of bin 0
        self.width = np.zeros(channels)  # one bin's width; 0 until the first part
        self.min = np.full(channels, np.inf)
        self.max = np.full(channels, -np.inf)

    @property
    def count(self) -> int:
        return int(self.counts[0].sum()) if self.channels else 0

    def add(self, x: np.ndarray) -> None:
        x = np.asarray(x, np.float64).reshape(len(x), -1)  # (N, C)
        if x.shape[1] != self.channels:
            raise ValueError(f"quantiles: expected {self.channels} channels, got shape {x.shape}")
        if len(x) == 0:
            return
        if not np.isfinite(x).all():
            raise ValueError("quantiles: values must be finite (NaN or Inf in the data)")
        lo, hi = x.min(0), x.max(0)
        first = self.width == 0
        if first.any():  # the first part sets the range (a tiny one for a constant channel)
            span = np.maximum(hi - lo, np.maximum(np.abs(lo), 1.0) * 1e-9)
            self.lo[first] = lo[first]
            self.width[first] = span[first] * (1 + 1e-9) / self.bins
        for c in np.flatnonzero((lo < self.lo) | (hi >= self.lo + self.bins * self.width)):
            self._extend(c, lo[c], hi[c])
        idx = np.floor((x - self.lo) / self.width).astype(np.int64)
        np.clip(idx, 0, self.bins - 1, out=idx)  # rounding at the top edge
        flat = idx + np.arange(self.channels) * self.bins
        self.counts += np.bincount(flat.ravel(), minlength=self.channels * self.bins).reshape(
            self.channels, self.bins)
        self.min, self.max = np.minimum(self.min, lo), np.maximum(self.max, hi)

    def _extend(self, c: int, lo: float, hi: float) -> None:
        """Double channel c's range (pairs of bins merged) until [lo, hi] lies inside it."""
        half = self.bins // 2
        while lo < self.lo[c] or hi >= self.lo[c] + self.bins * self.width[c]:
            merged = self.counts[c].reshape(half, 2).sum(1)
            self.counts[c] = 0
            if lo < self.lo[c]:  # grow downwards: the old range becomes the upper half
                self.counts[c, half:] = merged
                self.lo[c] -= self.bins * self.width[c]
            else:
                self.counts[c, :half] = merged
            self.width[c] *= 2

    def _order_statistic(self, c: int, cum: np.ndarray, j: int) -> float:
        """Channel c's j-th smallest value (0-based), to within its bin: the values of a bin
        taken as spread evenly across it."""
        k = int(np.searchsorted(cum, j, side="right"))
        before = cum[k - 1] if k else 0
        return float(self.lo[c] + self.width[c] * (k + (j - before + 0.5) / self.counts[c, k]))

    def quantile(self, q: float) -> np.ndarray:
        """(C,) the q-quantile of each channel (linear in rank as `np.quantile`), to one bin."""
        if not 0.0 <= q <= 1.0:
            raise ValueError(f"quantile: expected q in [0, 1], got {q}")
        if self.count == 0:
            raise ValueError("quantile: no data added")
        if q in (0.0, 1.0):  # the extremes are known exactly
            return (self.min if q == 0.0 else self.max).copy()
        out = np.empty(self.channels)
        for c in range(self.channels):
            cum = np.cumsum(self.counts[c])
            rank = q * (cum[-1] - 1)  # between order statistics j and j + 1, as np.quantile
            j = int(np.floor(rank))
            low, high = (self._order_statistic(c, cum, i) for i in (j, min(j + 1, cum[-1] - 1)))
            out[c] = low + (rank - j) * (high - low)
        return np.clip(out, self.min, self.max)


class RunningStats:
    """`compute_stats` of (N, D) data given in parts: min/max/mean/std exact (Chan's merge of
    per-part means and squared deviations), q01/q99 from `StreamingQuantiles`."""

    def __init__(self, bins: int = DEFAULT_BINS) -> None:
        self.bins = bins
        self.n = 0
        self.mean: np.ndarray | None = None
        self.m2: np.ndarray | None = None
        self.quantiles: StreamingQuantiles | None = None

    def add(self, x: np.ndarray) -> None:
        x = np.asarray(x, np.float64).reshape(len(x), -1)
        if len(x) == 0:
            return
        if self.quantiles is None:
            self.quantiles = StreamingQuantiles(x.shape[1], self.bins)
            self.mean, self.m2 = np.zeros(x.shape[1]), np.zeros(x.shape[1])
        self.quantiles.add(x)
        n, mean = len(x), x.mean(0)
        m2 = ((x - mean) ** 2).sum(0)
        total = self.n + n
        delta = mean - self.mean
        self.mean = self.mean + delta * (n / total)
        self.m2 = self.m2 + m2 + delta ** 2 * (self.n * n / total)
        self.n = total

    def result(self) -> dict[str, list[float]]:
        if self.quantiles is None:
            raise ValueError("statistics: no data added")
        q = self.quantiles
        return {"min": q.min.tolist(), "max": q.max.tolist(), "mean": self.mean.tolist(),
                "std": np.sqrt(self.m2 / self.n).tolist(), "q01": q.quantile(0.01).tolist(),
                "q99": q.quantile(0.99).tolist(), "count": [int(self.n)]}
