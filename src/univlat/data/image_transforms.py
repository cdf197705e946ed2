"""Camera-view transforms of the paper's appendix, in plain torch (no torchvision).

pad to square -> resize short edge to `resize` -> crop `crop_fraction` of each side's extent
(random position in training, centre at deployment) -> resize to `size` x `size`.

uint8 views on the CPU stay uint8 and channels-last throughout (PyTorch's vectorised uint8
resize: about 5x the float path at 224 px, and no float copy of a padded 640 x 640 frame);
the result is within one grey level of the float path. Training and deployment both pass
uint8 views, so they take the same path.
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
        x = images.reshape(-1, 3, H, W)
        as_uint8 = dtype == torch.uint8 and x.device.type == "cpu"
        x = x.contiguous(memory_format=torch.channels_last) if as_uint8 else x.float()
        side = max(H, W)  # pad to square, centred, with black borders
        top, left = (side - H) // 2, (side - W) // 2
        if H != W:
            x = F.pad(x, (left, side - W - left, top, side - H - top))
            if as_uint8:
                x = x.contiguous(memory_format=torch.channels_last)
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
        if dtype == torch.uint8 and not as_uint8:
            x = x.round().clamp(0, 255).to(torch.uint8)
        return x.contiguous().reshape(*lead, 3, self.size, self.size)
