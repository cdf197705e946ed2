"""Rerun views of whole-body touch: a recorded episode saved as `.rrd` and read back with
rerun's own reader holds every view on both timelines, one row per frame, and its skin images
are the garment's corrected counts on the fixed colour scale."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from univlat.tactile.layout import jq_garment

rr = pytest.importorskip("rerun")
pytest.importorskip("pyarrow")
pytest.importorskip("av")
pytest.importorskip("matplotlib")

FRAMES = 40


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    from univlat.data.report import episodes_to_lerobot
    from univlat.data.synthetic import make_backtap_episodes

    out = tmp_path_factory.mktemp("viz") / "backtap"
    return episodes_to_lerobot(make_backtap_episodes(2, seed=3, frames=FRAMES), out,
                               jq_garment())


@pytest.fixture(scope="module")
def recording(dataset, tmp_path_factory) -> tuple[Path, dict]:
    from univlat.cli import main

    path = tmp_path_factory.mktemp("rrd") / "ep1.rrd"
    assert main(["viz", str(dataset), "--episode", "1", "--save", str(path), "--quiet"]) == 0
    return path, _rows(path)


def _rows(path: Path) -> dict[str, list]:
    """Entity -> the record batches of its temporal chunks, read with rerun's own reader."""
    import warnings

    from rerun.recording import load_recording

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        rec = load_recording(str(path))
    out: dict[str, list] = {}
    for chunk in rec.chunks():
        if not chunk.is_static:
            out.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())
    return out


def _frames(batches: list) -> list[int]:
    return sorted(int(v) for b in batches for v in b.column("frame_index").to_pylist())


def test_a_saved_episode_holds_every_view_once_per_frame(recording):
    _, rows = recording
    layout = jq_garment()
    expected = {"/cameras/ego_view_left", "/cameras/ego_view_right", "/state", "/action",
                "/skin/body/map", "/skin/body/contacts", "/skin/robot/taxels", "/skin/mean",
                *(f"/skin/grid/{r}" for r in layout.region_names)}
    assert expected <= set(rows), sorted(expected - set(rows))
    for entity in expected:
        assert _frames(rows[entity]) == list(range(FRAMES)), entity
    import pyarrow as pa

    times = sorted(v / 1e9 for b in rows["/state"]  # durations in nanoseconds
                   for v in b.column("timestamp").cast(pa.int64()).to_pylist())
    assert np.allclose(np.diff(times), 1 / 50, atol=1e-6)  # the dataset's 50 Hz timestamps
    task = [t for b in rows["/events/task"] for ts in b.column("TextLog:text").to_pylist()
            for t in ts]
    assert any("back" in t.lower() for t in task)  # the episode's instruction, at frame 0


def test_skin_images_are_the_corrected_counts_on_the_fixed_scale(dataset, recording):
    from univlat.data.lerobot import LeRobotDataset
    from univlat.tactile.preprocess import correct, estimate_baseline
    from univlat.viz.skin_view import IMAGE_CELL_PX, colour_map

    _, rows = recording
    layout = jq_garment()
    raw = LeRobotDataset(dataset).load_episode(1, ["observation.tactile.torso"])[
        "observation.tactile.torso"].astype(np.float32)
    corrected = correct(raw, estimate_baseline(raw, 10), 2.0)
    region = next(r for r in layout.regions if r.name == "central_back")
    idx = np.asarray(region.channels)
    per_frame = {}
    for b in rows["/skin/grid/central_back"]:
        for f, buf, fmt in zip(b.column("frame_index").to_pylist(),
                               b.column("Image:buffer").to_pylist(),
                               b.column("Image:format").to_pylist(), strict=True):
            fmt = fmt[0] if isinstance(fmt, list) else fmt
            img = np.asarray(buf[0] if isinstance(buf[0], list) else buf, np.uint8)
            per_frame[int(f)] = img.reshape(fmt["height"], fmt["width"], 3)
    busiest = int(np.argmax(corrected[:, idx].sum(axis=1)))
    assert corrected[busiest, idx].max() > 2.0  # the back is touched in this episode
    want = colour_map(corrected[busiest, idx].reshape(region.grid))
    got = per_frame[busiest][::IMAGE_CELL_PX, ::IMAGE_CELL_PX]
    assert got.shape == (*region.grid, 3)
    np.testing.assert_array_equal(got, want)


def test_the_schematic_draws_every_patch_cell_once_and_each_sleeve_in_both_views():
    from univlat.viz.skin_view import Schematic, schematic_values

    layout = jq_garment()
    s = Schematic.of(layout)
    patches = sum(r.grid[0] * r.grid[1] for r in layout.regions if r.kind == "patch")
    sleeves = sum(2 * r.grid[0] for r in layout.regions if r.kind == "sleeve")
    assert len(s.mins) == patches + sleeves
    grids = [np.full(r.grid, float(k)) for k, r in enumerate(layout.regions)]
    values = s.values(schematic_values(grids, layout))
    np.testing.assert_array_equal(values, s.region.astype(np.float32))


def test_without_rerun_the_error_names_the_extra(monkeypatch, dataset, tmp_path, capsys):
    from univlat.cli import main

    monkeypatch.setitem(sys.modules, "rerun", None)
    assert main(["viz", str(dataset), "--save", str(tmp_path / "x.rrd"), "--quiet"]) == 2
    assert "univlat[viz]" in capsys.readouterr().err
    assert not (tmp_path / "x.rrd").exists()


# ---------------------------------------------------------------------------- live loops
class RecordingViz:
    """A stand-in viewer: what the deployment loop told it, in order."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def observation(self, frame_index, t, obs):
        self.calls.append(("observation", frame_index))

    def token(self, frame_index, t, token):
        self.calls.append(("token", frame_index))

    def event(self, kind, text):
        self.calls.append((kind, text))

    def kinds(self) -> list[str]:
        return [c[0] for c in self.calls if c[0] not in ("observation", "token")]


def test_the_deployment_loop_tells_its_viewer_swaps_run_outs_and_verdicts():
    from univlat.serve.deploy import DeploymentLoop, _Result
    from univlat.serve.scheduler import ChunkScheduler
    from univlat.serve.validity import TokenGuard

    class Clock:
        t = 10.0

        def __call__(self):
            return self.t

    class Sink:
        def send_token(self, token, frame_index):
            pass

    clock, viz = Clock(), RecordingViz()
    loop = DeploymentLoop(None, lambda t: {"t": t}, Sink(), ChunkScheduler(), clock=clock,
                          guard=TokenGuard(64, 0.5), viz=viz)

    def tick(result=None, n=1):
        for _ in range(n):
            if result is not None:
                loop._results.put(result)
                result = None
            loop.tick()
            while not loop._requests.empty():  # no inference thread: requests are dropped
                loop._requests.get_nowait()
            clock.t += 0.02

    tick()  # first tick: an observation is taken for the first request
    assert viz.calls[0] == ("observation", 0)
    tick(_Result(np.full((40, 64), 0.1, np.float32), clock.t, clock.t))
    assert viz.kinds() == ["swap"] and ("token", 0) in viz.calls
    tick(n=45)  # no new chunk: the 40 tokens run out, the last is held (said once)
    assert viz.kinds() == ["swap", "held"]
    bad = np.full((40, 64), 0.1, np.float32)
    bad[3, 5] = np.nan
    tick(_Result(bad, clock.t, clock.t))
    tick(_Result(None, clock.t, clock.t, error="ConnectionError: gone"))
    assert viz.kinds()[2:] == ["rejected", "failed"]
    rejected = next(text for kind, *text in viz.calls if kind == "rejected")
    assert "non-finite" in rejected[0]  # the validity check's own reason
    tick(_Result(np.full((40, 64), 0.9, np.float32), clock.t, clock.t))  # past the guard
    assert viz.kinds()[4:6] == ["swap", "blocked"]
    assert loop.stats.tokens_blocked >= 1 and loop.stats.rejected == 1


def test_the_deployment_viewer_logs_the_robots_observations(tmp_path):
    from univlat.viz.live import DeployViz

    layout = jq_garment()
    path = tmp_path / "deploy.rrd"
    viz = DeployViz(layout, ("ego_view_left",), {"save": str(path)})
    rng = np.random.default_rng(0)
    for k in range(3):
        obs = {"observation.images.ego_view_left": rng.integers(0, 255, (8, 8, 3), np.uint8),
               "observation.state": np.zeros(46, np.float32)}
        for d in layout.devices:
            obs[f"observation.tactile.{d.name}"] = np.full((4, d.channels), 20 + 10 * k,
                                                           np.uint8)
            obs[f"observation.tactile_baseline.{d.name}"] = np.full(d.channels, 20.0)
        viz.observation(5 * k, 0.1 * k, obs)
        viz.token(5 * k, 0.1 * k, np.zeros(64, np.float32))
    viz.event("swap", "chunk 1 swapped in")
    viz.close()
    rows = _rows(path)
    assert _frames(rows["/cameras/ego_view_left"]) == [0, 5, 10]
    assert _frames(rows["/action"]) == [0, 5, 10]
    means = [v for b in rows["/skin/mean"] for v in b.column("Scalars:scalars").to_pylist()]
    assert [round(m[0]) for m in means] == [0, 10, 20]  # newest frame minus the baseline


def test_a_simulated_episode_is_logged_live_with_the_taxels_where_the_robot_is(tmp_path,
                                                                               monkeypatch):
    pytest.importorskip("mujoco")
    pytest.importorskip("gymnasium")
    from univlat.sim.env import G1SkinEnv
    from univlat.sim.rollout import ConstantController, run_episode
    from univlat.sim.tasks import make_task
    from univlat.viz.live import SimEpisodeViz

    monkeypatch.setattr(G1SkinEnv, "max_steps", property(lambda self: 50))  # 1 s of it
    env = G1SkinEnv(make_task("backtap"))
    viz = SimEpisodeViz({"save": str(tmp_path / "sim.rrd")}, many=True)
    from univlat.sim.decoder import encode_command

    run_episode(env, ConstantController(encode_command()), seed=7, observer=viz)
    env.close()
    rows = _rows(tmp_path / "sim_7.rrd")  # one file per episode when there are several
    assert _frames(rows["/state"]) == list(range(50))
    assert _frames(rows["/cameras/ego_view_left"]) == list(range(0, 50, 5))  # 10 Hz camera
    taxels = rows["/skin/robot/taxels"][0]
    points = np.asarray(taxels.column("Points3D:positions").to_pylist()[0])
    assert points.shape == (112 + 2 * 256, 3)
    assert 0.6 < np.median(points[:, 2]) < 1.4  # on the standing robot's torso and arms
    texts = [t for b in rows["/events/task"] for ts in b.column("TextLog:text").to_pylist()
             for t in ts]
    assert texts[0].startswith("task: ")  # the instruction first, the outcome last
    assert texts[-1] == "success" or texts[-1].startswith("failed: ")


def test_without_a_display_the_viewer_is_not_spawned_blindly(monkeypatch, dataset, capsys):
    from univlat.cli import main

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    assert main(["viz", str(dataset), "--quiet"]) == 2
    assert "--save FILE.rrd" in capsys.readouterr().err


def test_sim_eval_viz_writes_each_episode_through_its_worker(tmp_path):
    pytest.importorskip("mujoco")
    pytest.importorskip("gymnasium")
    from univlat.cli import main

    out = tmp_path / "run.rrd"
    assert main(["sim", "eval", "--policy", "stand", "--task", "backtap", "--episodes", "1",
                 "--workers", "1", "--viz-save", str(out), "--quiet",
                 "--out", str(tmp_path / "eval")]) == 0
    rows = _rows(out)  # one episode: the file under its own name
    assert len(_frames(rows["/state"])) == 1500  # the whole 30 s episode at 50 Hz
    texts = [t for b in rows["/events/task"] for ts in b.column("TextLog:text").to_pylist()
             for t in ts]
    assert texts[-1].startswith("failed: ")  # standing never walks with the touch


def test_sim_eval_viz_without_rerun_fails_before_any_episode(monkeypatch, tmp_path, capsys):
    from univlat.cli import main

    monkeypatch.setitem(sys.modules, "rerun", None)
    assert main(["sim", "eval", "--policy", "stand", "--task", "backtap", "--episodes", "1",
                 "--viz", "--quiet", "--out", str(tmp_path / "eval")]) == 2
    assert "univlat[viz]" in capsys.readouterr().err
    assert not (tmp_path / "eval" / "episodes.jsonl").exists()


def test_the_body_map_image_fills_each_cell_with_its_colour():
    from univlat.viz.skin_view import BodyMapImage, Schematic, colour_map

    s = Schematic.of(jq_garment())
    image = BodyMapImage(s)
    values = np.zeros(len(s.mins), np.float32)
    k = int(np.flatnonzero(s.region == 1)[7])  # a central-back cell
    values[k] = 45.0
    img = image.render(values)
    col, row = image.to_pixels(s.centres[k:k + 1])[0].astype(int)
    np.testing.assert_array_equal(img[row, col], colour_map(45.0))
    others = image.cell_of_pixel >= 0
    others &= image.cell_of_pixel != k
    assert (img[others] == colour_map(0.0)).all()
    assert (img[0, 0] == BodyMapImage.BACKGROUND).all()


def test_viz_logs_a_span_of_frames(dataset, tmp_path):
    from univlat.cli import main

    path = tmp_path / "span.rrd"
    assert main(["viz", str(dataset), "--frames", "10:25", "--save", str(path), "--quiet"]) == 0
    assert _frames(_rows(path)["/state"]) == list(range(10, 25))
    assert main(["viz", str(dataset), "--frames", "30:99", "--save", str(path), "--quiet"]) == 2
