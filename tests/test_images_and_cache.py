from __future__ import annotations

import numpy as np
import torch

from univlat.config import BackboneConfig
from univlat.data.image_transforms import ViewTransform
from univlat.data.synthetic import make_backtap_episodes
from univlat.model.backbone import ToyBackbone
from univlat.model.visual_cache import cache_visual_features


def test_view_transform_pads_to_square_then_crops_95_percent():
    img = torch.zeros(1, 3, 40, 80, dtype=torch.uint8)
    img[..., :, :] = 200  # a wide view: padding adds black bands above and below
    out = ViewTransform(size=32, resize=40, crop_fraction=0.95)(img)
    assert out.shape == (1, 3, 32, 32) and out.dtype == torch.uint8
    assert out[0, 0, 0, 16] < 50 and out[0, 0, 16, 16] == 200  # band, then the image
    centre = ViewTransform(size=64, resize=64, train=False)
    x = torch.randint(0, 255, (2, 2, 3, 64, 64), dtype=torch.uint8)
    torch.testing.assert_close(centre(x), centre(x))  # deterministic at deployment
    train = ViewTransform(size=64, resize=64, train=True)
    g = torch.Generator().manual_seed(0)
    crops = {tuple(train(x, generator=g).flatten()[:50].tolist()) for _ in range(6)}
    assert len(crops) > 1  # random crop positions in training
    assert ViewTransform(size=16, resize=16)(torch.rand(5, 3, 20, 20)).shape == (5, 3, 16, 16)


def test_visual_cache_is_reused_and_keyed_by_transform(tmp_path):
    backbone = ToyBackbone(BackboneConfig(kind="toy"), 32)
    eps = make_backtap_episodes(2, seed=0, frames=20)
    for i, e in enumerate(eps):
        e.source = f"test#{i}"
    cache_visual_features(eps, backbone, progress=False, cache_dir=tmp_path, keep_images=True)
    assert len(list(tmp_path.glob("*.npy"))) == 2
    first = eps[0].image_features.copy()
    eps[0].image_features = None
    eps[0].images = eps[0].images * 0  # if the cache is used, these pixels are never encoded
    cache_visual_features(eps[:1], backbone, progress=False, cache_dir=tmp_path,
                          keep_images=True)
    np.testing.assert_array_equal(eps[0].image_features, first)
    eps[0].image_features = None
    cache_visual_features(eps[:1], backbone, progress=False, cache_dir=tmp_path,
                          transform=ViewTransform(size=64, resize=64), keep_images=True)
    assert len(list(tmp_path.glob("*.npy"))) == 3  # another transform, another entry
    assert not np.array_equal(eps[0].image_features, first)


def test_windows_apply_the_training_view_transform_to_raw_frames():
    from univlat.data.windows import WindowDataset

    eps = make_backtap_episodes(1, seed=0, frames=20)
    ds = WindowDataset(eps, chunk=5, image_transform=ViewTransform(size=48, resize=64, train=True))
    s = ds[3]
    assert s["images"].shape == (2, 3, 48, 48) and s["images_future"].shape == (4, 2, 3, 48, 48)
    assert s["images"].dtype == torch.uint8


def test_uint8_views_take_the_uint8_path_within_two_grey_levels_of_the_float_one():
    g = torch.Generator().manual_seed(0)
    for shape, tr in (((4, 2, 3, 48, 64), ViewTransform(size=32, resize=40)),
                      ((3, 3, 30, 30), ViewTransform(size=36, resize=30))):
        views = torch.randint(0, 256, shape, dtype=torch.uint8, generator=g)
        fast = tr(views)
        slow = tr(views.float()).round().clamp(0, 255).to(torch.uint8)
        assert fast.dtype == torch.uint8 and fast.shape == slow.shape and fast.is_contiguous()
        assert (fast.int() - slow.int()).abs().max() <= 2
