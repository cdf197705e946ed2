"""Streamed frames: segments decoded from video equal the whole episode's frames, the planned
order covers every window once per epoch across ranks and workers and keeps each worker on a
few resident segments, and streamed windows equal held ones."""

from __future__ import annotations

import pickle
import subprocess
import sys

import numpy as np
import pytest
import torch

from univlat.data.image_transforms import ViewTransform
from univlat.data.lerobot import DatasetError, LeRobotDataset
from univlat.data.lerobot_source import load_episodes
from univlat.data.report import episodes_to_lerobot
from univlat.data.streaming import SegmentCache, SegmentPlan, TransformedFrames
from univlat.data.synthetic import make_backtap_episodes
from univlat.data.windows import WindowDataset
from univlat.model.visual_cache import keep_raw_frames
from univlat.tactile.layout import jq_garment
from univlat.tactile.preprocess import TactilePreprocessor
from univlat.train.schedule import SegmentBatchSampler, StepBatchSampler

pytest.importorskip("pyarrow")
pytest.importorskip("av")


@pytest.fixture(scope="module", params=["libx264", "libsvtav1"])
def recorded(request, tmp_path_factory):
    """Three episodes in one video file per camera: x264's long groups of pictures (a seek
    lands on the episode's first frame) and AV1 with LeRobot's g=2."""
    root = tmp_path_factory.mktemp("stream") / "backtap"
    episodes_to_lerobot(make_backtap_episodes(3, seed=5, frames=90), root, jq_garment(),
                        codec=request.param)
    return root


def _episodes(root, defer: bool):
    return load_episodes([root], TactilePreprocessor(jq_garment()), progress=False,
                         defer_frames=defer)


def test_a_segment_decodes_to_the_same_frames_as_its_episode(recorded):
    ds = LeRobotDataset(recorded)
    key = ds.video_keys[0]
    whole = ds.load_episode(1, [key])[key]
    for start, stop in ((0, 20), (37, 61), (70, 90)):
        np.testing.assert_array_equal(ds.video_frames(1, key, start, stop), whole[start:stop])
    with pytest.raises(DatasetError, match=r"frames \[80, 95\) outside the episode's 90"):
        ds.video_frames(1, key, 80, 95)


def test_a_forked_worker_decodes_after_its_parent_did(recorded):
    """Data-loader workers are forked from a process that has decoded video: FFmpeg's
    threaded colour conversion deadlocked there (a hang, so run in a subprocess)."""
    code = (f"import os; from univlat.data.lerobot import LeRobotDataset as D\n"
            f"ds = D({str(recorded)!r}); k = ds.video_keys[0]; ds.video_frames(0, k, 5, 25)\n"
            f"pid = os.fork()\n"
            f"if pid == 0:\n    D({str(recorded)!r}).video_frames(1, k, 30, 50); os._exit(0)\n"
            f"_, status = os.waitpid(pid, 0); raise SystemExit(status)\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_the_order_covers_every_window_once_across_ranks_and_workers():
    plan = SegmentPlan((90, 57, 130, 41), length=10)
    n = sum(plan.lengths)
    world, workers, micro = 2, 3, 4
    seen = []
    samplers = [SegmentBatchSampler(plan, micro, world, r, seed=3, workers=workers, resident=2)
                for r in range(world)]
    per_rank = n // (world * micro)  # whole epochs worth of batches, per rank
    for s in samplers:
        seen += [i for g in range(per_rank) for i in s.batch(g)]
    # every position of the epoch is served by exactly one rank: the leftover < world * micro
    assert len(seen) == len(set(seen)) and n - len(seen) < world * micro
    order = samplers[0].epoch_order(0)
    assert sorted(order.tolist()) == list(range(n))
    assert not np.array_equal(order, samplers[0].epoch_order(1))  # a new shuffle each epoch


def test_each_worker_decodes_its_own_segments_about_once_per_epoch():
    """A worker receives batches g = w (mod workers); replaying them through a cache of
    `resident` segments decodes each segment about once, where a full shuffle re-decodes."""
    plan = SegmentPlan((300, 250, 400, 180, 320), length=25)
    firsts, _, _ = plan.segments()
    n, micro, workers, resident = sum(plan.lengths), 8, 2, 4
    epoch_batches = n // micro

    def decodes(sampler) -> int:
        total = 0
        for w in range(workers):
            cache = SegmentCache(resident)
            for g in range(w, epoch_batches, workers):
                for i in sampler.batch(g):
                    ep = int(np.searchsorted(plan.offsets, i, side="right") - 1)
                    cache.get(plan.key(ep, i - int(plan.offsets[ep])), lambda: np.zeros(1))
            total += cache.decoded
        return total

    local = decodes(SegmentBatchSampler(plan, micro, seed=1, workers=workers,
                                        resident=resident))
    assert len(firsts) <= local <= 1.1 * len(firsts)
    shuffled = StepBatchSampler(n, micro, seed=1)
    assert decodes(shuffled) > 10 * len(firsts)


def test_a_resumed_sampler_replays_the_same_batches():
    plan = SegmentPlan((120, 80), length=16)
    full = SegmentBatchSampler(plan, 5, seed=9, workers=2)
    resumed = SegmentBatchSampler(plan, 5, seed=9, workers=2, start=37)
    stream = iter(resumed)
    for g in range(37, 80):  # across the epoch boundary (200 windows = 40 batches)
        assert next(stream) == full.batch(g)


@pytest.mark.parametrize("transform", [None, ViewTransform(size=32, resize=40)])
def test_streamed_windows_equal_held_windows(recorded, transform):
    held, streamed = _episodes(recorded, True), _episodes(recorded, True)
    keep_raw_frames(held, transform)
    keep_raw_frames(streamed, transform, hold=False)
    assert all(e.images is None for e in streamed) and all(e.images is not None for e in held)
    a, b = WindowDataset(held), WindowDataset(streamed, segment_frames=16, resident_segments=3)
    assert a.plan is None and b.plan is not None
    b = pickle.loads(pickle.dumps(b))  # what a data-loader worker holds
    sampler = SegmentBatchSampler(b.plan, 8, seed=0, resident=3)
    for g in range(len(b) // 8):
        for i in sampler.batch(g):
            x, y = a[i], b[i]
            for key in ("images", "images_future", "image_mask", "tactile", "action"):
                torch.testing.assert_close(y[key], x[key], rtol=0, atol=0)
    assert len(b.segments._held) <= 3
    # 3 episodes of 90 frames = 18 segments of 16 anchors: each decoded about once
    assert 18 <= b.segments.decoded <= 20


def test_transformed_frames_survive_pickling_and_cut_segments(recorded):
    src = _episodes(recorded, True)[2].frame_source
    wrapped = pickle.loads(pickle.dumps(TransformedFrames(src, ViewTransform(size=24,
                                                                            resize=30))))
    whole = wrapped()
    assert whole.shape[1:] == (2, 24, 24, 3) and wrapped.views == 2
    np.testing.assert_array_equal(wrapped.segment(10, 30), whole[10:30])


def test_training_streams_frames_through_workers_in_the_planned_order(recorded, tmp_path):
    """The from-scratch baseline on a LeRobot dataset: no episode holds frames, two data-loader
    workers decode segments, and the run reads exactly the planned batches."""
    import json

    from conftest import tiny_config

    from univlat.model.backbone import build_backbone
    from univlat.train.inputs import layout_overrides, lerobot_training_inputs
    from univlat.train.trainer import RunSettings, train_policy

    layout = jq_garment()
    cfg = tiny_config("diffusion_policy", **{"optim.steps": 6, "optim.batch_size": 4,
                                             "backbone.image_size": 32,
                                             **layout_overrides(layout)})
    encoder = build_backbone(cfg.backbone, cfg.head.backbone_embedding_dim)
    episodes, norm = lerobot_training_inputs([recorded], cfg, layout, encoder, cache_dir=False,
                                             progress=False)
    assert all(e.images is None for e in episodes)
    ds = WindowDataset(episodes, history=cfg.tactile.history, horizon=cfg.prediction.horizon,
                       chunk=cfg.head.action_horizon, normalizer=norm, segment_frames=20,
                       resident_segments=2)
    assert ds[5]["images"].shape == (2, 3, 32, 32)
    run = RunSettings(out_dir=tmp_path / "run", num_workers=2, progress=False,
                      tensorboard=False, log_windows=True, save_every=100)
    _, last = train_policy(cfg, ds, norm, run)
    assert torch.isfinite(torch.tensor(last["loss"]))
    rows = [json.loads(line) for line in
            (tmp_path / "run" / "windows_rank0.jsonl").read_text().splitlines()]
    sampler = SegmentBatchSampler(ds.plan, 4, seed=cfg.optim.seed, workers=2, resident=2)
    assert [r["windows"] for r in rows] == [sampler.batch(g) for g in range(6)]


@pytest.mark.slow
def test_two_processes_stream_disjoint_windows_in_the_planned_order(recorded, tmp_path,
                                                                   request):
    """`univlat train` on 2 processes x 2 data-loader workers of streamed frames: no window
    is read twice across the ranks, and each rank reads its planned batches (for the segment
    size and residency given on the command line). Both ranks write the column cache at once:
    one file per episode lands, none half-written."""
    import json
    import os

    if request.node.callspec.params["recorded"] != "libx264":
        pytest.skip("one codec is enough for the process test")
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
           "--master_port", "29519", "-m", "univlat.cli", "train", "--data", str(recorded),
           "--variant", "diffusion_policy", "--preset", "tiny", "--steps", "8",
           "--batch-size", "4", "--workers", "2", "--log-windows", "--quiet",
           "--no-tensorboard", "--cache-dir", str(tmp_path / "cache"), "--segment-frames", "10",
           "--resident-segments", "4", "--set", "backbone.image_size=32", "--out", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    ranks = [[json.loads(line)["windows"] for line in
              (out / f"windows_rank{r}.jsonl").read_text().splitlines()] for r in (0, 1)]
    seen = [w for rank in ranks for batch in rank for w in batch]
    assert len(seen) == 2 * 8 * 2 and len(set(seen)) == len(seen)  # 270 windows: no wrap
    plan = SegmentPlan((90, 90, 90), 10)  # 7 segments a stream: residency 4 shows
    for r in (0, 1):
        sampler = SegmentBatchSampler(plan, 2, world=2, rank=r, seed=42, workers=2, resident=4)
        assert ranks[r] == [sampler.batch(g) for g in range(8)]
    columns = tmp_path / "cache" / "columns"
    assert len(list(columns.glob("*.npy"))) == 3 and not list(columns.glob("*.tmp*"))
