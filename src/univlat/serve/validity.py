"""The pre-execution action validity check: a chunk is used only if every token is sane.

SONIC's public deployment drops a chunk when max |token| > 1.25, but `nan > 1.25` is False, so
a NaN chunk passes there. This check adds shape and finiteness before the bound.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TOKEN_BOUND = 1.25  # generous margin over SONIC's FSQ range [-1, 1)


@dataclass(frozen=True)
class Verdict:
    ok: bool
    reason: str = ""


@dataclass(frozen=True)
class ChunkValidator:
    horizon: int = 40
    dim: int = 64
    bound: float = TOKEN_BOUND

    def __call__(self, chunk: object) -> Verdict:
        if not isinstance(chunk, np.ndarray):
            return Verdict(False, f"expected an array, got {type(chunk).__name__}")
        if chunk.shape != (self.horizon, self.dim):
            return Verdict(False, f"expected shape ({self.horizon}, {self.dim}), got "
                                  f"{chunk.shape}")
        if chunk.dtype.kind not in "fiu":
            return Verdict(False, f"expected a float chunk, got dtype {chunk.dtype}")
        finite = np.isfinite(chunk)
        if not finite.all():
            step, dim = np.argwhere(~finite)[0]
            return Verdict(False, f"non-finite token value {chunk[step, dim]} at step {step}, "
                                  f"dim {dim}")
        peak = float(np.abs(chunk).max())
        if peak > self.bound:
            step, dim = np.unravel_index(int(np.abs(chunk).argmax()), chunk.shape)
            return Verdict(False, f"max |token| {peak:.3f} > {self.bound} at step {step}, "
                                  f"dim {dim}")
        return Verdict(True)
