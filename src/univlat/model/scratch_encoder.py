"""A small image encoder trained from random init: the from-scratch baseline's vision.

Diffusion Policy (Chi et al. 2023) trains a separate ResNet-18 per camera view, with GroupNorm
instead of BatchNorm (robust with small batches and the EMA-free setting here), spatial-softmax
keypoint pooling instead of global average pooling (keeps *where* things are), a linear map to
a per-view feature, and random crops in training / centre crops at deployment. This is the same
design at the scale of 64 x 64 simulator views: a few stride-2 conv stages per view.

It has no text encoder (one policy per task: the instruction is ignored) and nothing frozen,
so frames reach it raw (uint8) and the visual-feature cache skips it (`needs_raw_frames`).
"""

from __future__ import annotations

import itertools

import torch
from torch import nn

from univlat.config import BackboneConfig


class SpatialSoftmax(nn.Module):
    """Feature map (N, C, h, w) -> K expected keypoint positions (N, 2K) in [-1, 1]."""

    def __init__(self, channels: int, keypoints: int) -> None:
        super().__init__()
        self.to_keypoints = nn.Conv2d(channels, keypoints, kernel_size=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        heat = self.to_keypoints(x)  # (N, K, h, w)
        N, K, h, w = heat.shape
        attn = heat.flatten(2).softmax(dim=-1)  # (N, K, h*w)
        ys = torch.linspace(-1.0, 1.0, h, device=x.device, dtype=attn.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=x.device, dtype=attn.dtype)
        grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
        grid = torch.stack([grid_x.reshape(-1), grid_y.reshape(-1)], dim=-1)  # (h*w, 2)
        return (attn @ grid).reshape(N, 2 * K)


def _conv_stage(c_in: int, c_out: int) -> nn.Sequential:
    """Halve the resolution, then one more conv; GroupNorm(8) + ReLU after each."""
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride=2, padding=1), nn.GroupNorm(8, c_out), nn.ReLU(),
        nn.Conv2d(c_out, c_out, 3, padding=1), nn.GroupNorm(8, c_out), nn.ReLU(),
    )


class ViewEncoder(nn.Module):
    """One camera view (N, 3, h, w) float in [0, 1] -> (N, feature_dim)."""

    def __init__(self, cfg: BackboneConfig) -> None:
        super().__init__()
        widths = (3, *cfg.scratch_channels)
        self.stages = nn.Sequential(*(_conv_stage(a, b) for a, b in itertools.pairwise(widths)))
        self.pool = SpatialSoftmax(widths[-1], cfg.scratch_keypoints)
        self.out = nn.Linear(2 * cfg.scratch_keypoints, cfg.scratch_feature_dim)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.out(self.pool(self.stages(images * 2.0 - 1.0)))


def crop_views(images: torch.Tensor, size: int, random: bool) -> torch.Tensor:
    """(N, 3, H, W) -> (N, 3, size, size): an independent random crop per image (training)
    or the centre crop (deployment), as robomimic's CropRandomizer in Diffusion Policy."""
    N, _, H, W = images.shape
    if not random:
        top, left = (H - size) // 2, (W - size) // 2
        return images[..., top : top + size, left : left + size]
    top = torch.randint(0, H - size + 1, (N,), device=images.device)
    left = torch.randint(0, W - size + 1, (N,), device=images.device)
    offsets = torch.arange(size, device=images.device)
    rows = (top[:, None] + offsets)[:, None, :, None].expand(N, 3, size, W)
    out = images.gather(2, rows)  # (N, 3, size, W)
    cols = (left[:, None] + offsets)[:, None, None, :].expand(N, 3, size, size)
    return out.gather(3, cols)


class ScratchImageEncoder(nn.Module):
    """Raw views (B, V, 3, H, W), uint8 or float in [0, 1] -> one global image feature
    (B, V * feature_dim): a separate encoder per view, features of masked views zeroed."""

    #: frames must reach this encoder raw: there is no frozen encoder whose output to cache
    needs_raw_frames = True

    def __init__(self, cfg: BackboneConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.views = nn.ModuleList(ViewEncoder(cfg) for _ in range(cfg.num_views))

    @property
    def output_dim(self) -> int:
        return self.cfg.num_views * self.cfg.scratch_feature_dim

    def forward(self, images: torch.Tensor, image_mask: torch.Tensor | None = None
                ) -> torch.Tensor:
        if images.ndim != 5 or images.shape[2] != 3:
            raise ValueError(f"images: expected shape (B, V, 3, H, W), got {tuple(images.shape)}")
        V, H, W = images.shape[1], images.shape[3], images.shape[4]
        if len(self.views) != V:
            raise ValueError(f"images: backbone.num_views={len(self.views)}, got {V} views")
        device = self.views[0].out.weight.device
        x = images.to(device)
        x = x.float() / 255.0 if x.dtype == torch.uint8 else x.float()
        size = max(1, round(self.cfg.scratch_crop_fraction * min(H, W)))
        feats = [enc(crop_views(x[:, v], size, random=self.training))
                 for v, enc in enumerate(self.views)]  # V x (B, D)
        out = torch.stack(feats, dim=1)  # (B, V, D)
        if image_mask is not None:
            out = out * image_mask.to(device)[..., None].to(out.dtype)
        return out.flatten(1)
