from __future__ import annotations

import numpy as np
import pytest

from univlat.data.rollout_trace import write_rollout
from univlat.eval.bodymap import (
    BACK_DX,
    body_map_from_dataset,
    body_map_from_rollout,
    body_map_strip,
    body_map_video,
    region_intensity,
    region_means,
    render_body_map,
)
from univlat.eval.contact import new_figure
from univlat.tactile.layout import jq_garment

LAYOUT = jq_garment()
PRESS = slice(20, 30)  # frames of the chest press


def _region(name: str):
    return next(r for r in LAYOUT.regions if r.name == name)


def _frames(T: int = 50, seed: int = 0) -> dict[str, np.ndarray]:
    """Every device at a per-channel offset; chest cells (2, 3) and (2, 4) pressed +40 for
    frames 20..29; the right sleeve's axial row 12 pressed +40 on 4 of its 16 columns."""
    rng = np.random.default_rng(seed)
    out = {d.name: np.repeat(rng.integers(5, 30, (1, d.channels)), T, 0).astype(np.int64)
           for d in LAYOUT.devices}
    chest = np.asarray(_region("chest").channels).reshape(6, 8)
    out["torso"][PRESS, chest[2, 3]] += 40
    out["torso"][PRESS, chest[2, 4]] += 40
    sleeve = np.asarray(_region("right_arm").channels).reshape(16, 16)
    out["right_arm"][30:, sleeve[12, :4]] += 40
    out["left_arm"][30:, :] += 1  # under the deadband: no contact
    return {k: v.astype(np.uint8) for k, v in out.items()}


def test_chest_press_lights_the_chest_cells():
    grids = region_intensity(_frames(), LAYOUT)
    assert list(grids) == list(LAYOUT.region_names)
    chest = grids["chest"]
    assert chest.shape == (50, 6, 8)
    assert chest[25, 2, 3] == pytest.approx(40.0) and chest[25, 2, 4] == pytest.approx(40.0)
    assert chest.sum() == pytest.approx(2 * 40.0 * 10)  # nothing else, nowhere else in time
    assert chest[19].max() == 0.0 and chest[30].max() == 0.0
    for name in ("central_back", "left_upper_back", "right_upper_back", "left_shoulder",
                 "right_shoulder", "left_arm"):
        assert grids[name].max() == 0.0, name
    arm = grids["right_arm"]
    assert arm.shape == (50, 16)  # the axial profile, pooled around the arm
    assert arm[40, 12] == pytest.approx(40.0 * 4 / 16)
    assert arm[40].sum() == pytest.approx(10.0) and arm[:30].max() == 0.0
    means = region_means(grids, LAYOUT)
    assert means.shape == (8, 50)
    assert means[0, 25] == pytest.approx(80.0 / 48) and means[0, 10] == 0.0


def test_explicit_baseline_and_deadband():
    frames = _frames()
    zero = {d.name: np.zeros(d.channels) for d in LAYOUT.devices}
    raw = region_intensity(frames, LAYOUT, baseline=zero)  # offsets now count as contact
    assert raw["central_back"].min() > 0.0
    loose = region_intensity(frames, LAYOUT, deadband=0.5)
    assert loose["left_arm"][40].min() == pytest.approx(1.0)  # +1 passes a 0.5 deadband
    with pytest.raises(KeyError, match="right_arm"):
        region_intensity({k: v for k, v in frames.items() if k != "right_arm"}, LAYOUT)


def _cell_x(coll, i: int) -> float:
    return float(coll.get_paths()[i].get_extents().x0)


def test_render_places_cells_by_layout_convention():
    grids = region_intensity(_frames(), LAYOUT)
    fig = new_figure()
    artists = render_body_map({k: g[25] for k, g in grids.items()}, LAYOUT, fig.subplots())
    (chest,) = artists["chest"]
    np.testing.assert_allclose(chest.get_array(), grids["chest"][25].ravel())
    assert _cell_x(chest, 0) < _cell_x(chest, 7) < BACK_DX  # front: the robot's right on the left
    (back,) = artists["central_back"]
    assert _cell_x(back, 0) > _cell_x(back, 7) > BACK_DX  # back view: mirrored
    assert len(artists["right_arm"]) == 2 and len(artists["right_arm"][0].get_paths()) == 16
    with pytest.raises(KeyError, match="chest"):
        render_body_map({"central_back": grids["central_back"][0]}, LAYOUT, fig.subplots())


def test_strip_png(tmp_path):
    from PIL import Image

    frames = _frames()
    times = np.arange(50) / 20  # 2.45 s
    path = body_map_strip(frames, times, LAYOUT, tmp_path / "ep_bodymap.png", every_s=0.5,
                          events=[(1.0, "handover"), (1.6, "place:box")], title="episode")
    assert path.stat().st_size > 20_000
    with Image.open(path) as im:
        assert im.format == "PNG" and im.width >= 1000 and im.height >= 500
    assert not list(tmp_path.glob(".*tmp*"))
    with pytest.raises(ValueError, match="times"):
        body_map_strip(frames, times[:-1], LAYOUT, tmp_path / "x.png")


def test_video_frame_count(tmp_path):
    av = pytest.importorskip("av")
    path = body_map_video(_frames(), np.arange(50) / 50, None, tmp_path / "v.mp4", fps=10)
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        decoded = list(container.decode(stream))
    assert len(decoded) == 10  # 0.0 .. 0.9 s at 10 fps
    assert stream.width % 2 == 0 and stream.height % 2 == 0
    assert not list(tmp_path.glob(".*tmp*"))


def test_from_rollout_and_dataset(tmp_path):
    frames = _frames(40)
    times = np.arange(40) / 20
    npz = write_rollout(tmp_path / "episode_3.npz", times, frames, [(0.5, "handover")], "run")
    out = body_map_from_rollout(npz, tmp_path / "maps")
    assert out["png"] == tmp_path / "maps" / "episode_3_bodymap.png"
    assert out["png"].stat().st_size > 10_000 and "mp4" not in out

    pytest.importorskip("pyarrow")
    from univlat.data.lerobot_writer import LeRobotWriter

    feats = {f"observation.tactile.{d.name}": {"dtype": "uint8", "shape": [d.channels],
                                               "names": None} for d in LAYOUT.devices}
    w = LeRobotWriter(tmp_path / "ds", fps=20, features=feats)
    w.add_episode({f"observation.tactile.{k}": v for k, v in frames.items()}, task="basket")
    root = w.finalize()
    out = body_map_from_dataset(root, 0, tmp_path / "maps", video=True, fps=5)
    assert out["png"].name == "ds_ep000_bodymap.png" and out["png"].stat().st_size > 10_000
    assert out["mp4"].name == "ds_ep000_bodymap.mp4" and out["mp4"].stat().st_size > 0

    partial = write_rollout(tmp_path / "arm_only.npz", times, {"right_arm": frames["right_arm"]})
    with pytest.raises(KeyError, match="torso"):
        body_map_from_rollout(partial, tmp_path / "maps")
