"""Camera-view transforms of the paper's appendix, in plain torch (no torchvision).

pad to square -> resize short edge to `resize` -> crop `crop_fraction` of each side's extent
(random position in training, centre at deployment) -> resize to `size` x `size`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class ViewTransform:
    size: int = 256
    resize: int = 256
    crop_fraction: float = 0.95
    train: bool = False

    def __call__(self, images: torch.Tensor, generator: torch.Generator | None = None
                 ) -> torch.Tensor:
        """images (..., 3, H, W) uint8 or float -> (..., 3, size, size), same dtype."""
        if images.ndim < 3 or images.shape[-3] != 3:
            raise ValueError(f"images: expected (..., 3, H, W), got {tuple(images.shape)}")
        lead, (H, W) = images.shape[:-3], images.shape[-2:]
        dtype = images.dtype
        x = images.reshape(-1, 3, H, W).float()
        side = max(H, W)  # pad to square, centred, with black borders
        top, left = (side - H) // 2, (side - W) // 2
        x = F.pad(x, (left, side - W - left, top, side - H - top))
        if side != self.resize:
            x = F.interpolate(x, size=(self.resize, self.resize), mode="bilinear",
                              align_corners=False, antialias=True)
        crop = max(1, round(self.crop_fraction * self.resize))
        slack = self.resize - crop
        if self.train and slack > 0:
            oy, ox = (int(v) for v in torch.randint(0, slack + 1, (2,), generator=generator))
        else:
            oy = ox = slack // 2
        x = x[..., oy : oy + crop, ox : ox + crop]
        if crop != self.size:
            x = F.interpolate(x, size=(self.size, self.size), mode="bilinear",
                              align_corners=False, antialias=True)
        if dtype == torch.uint8:
            x = x.round().clamp(0, 255).to(torch.uint8)
        return x.reshape(*lead, 3, self.size, self.size)
