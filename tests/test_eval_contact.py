from __future__ import annotations

import json

import numpy as np
import pytest

from univlat.data.rollout_trace import read_rollout, write_rollout
from univlat.eval.contact import (
    ContactTrace,
    arm_response,
    dataset_events,
    plot_contact_dynamics,
    summarise,
    trace_from_dataset,
    trace_from_frames,
    trace_from_rollout,
)

EVENTS = [[1.0, "handover"], [2.0, "place:bowl"], [3.0, "place:box"], [4.5, "remove"]]


def _arm_frames(T: int = 60, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Right-sleeve counts: a per-channel offset, then a press that grows after frame 20."""
    rng = np.random.default_rng(seed)
    base = rng.integers(5, 30, 256).astype(np.float64)
    press = np.zeros((T, 256))
    press[20:, 40:80] = np.linspace(0, 40, T - 20)[:, None]
    return (base + press).astype(np.uint8), base


def test_arm_response_by_hand():
    raw = np.full((3, 256), 10, np.uint8)
    raw[1, [0, 1, 2]] = [11, 13, 20]  # deviations 1, 3, 10 -> max(x - 2, 0) = 0, 1, 8
    raw[2, 5], raw[2, 6] = 0, 14  # a negative deviation contributes 0, not |x| - 2
    y = arm_response(raw, np.full(256, 10.0))
    np.testing.assert_allclose(y, [0.0, (0 + 1 + 8) / 256, (0 + 2) / 256])
    assert arm_response(raw, np.full(256, 10.0), deadband=0.0)[1] == pytest.approx(14 / 256)


def test_arm_response_shape_errors_name_the_argument():
    with pytest.raises(ValueError, match=r"raw: expected shape \(T, C\).*\(256,\)"):
        arm_response(np.zeros(256), np.zeros(256))
    with pytest.raises(ValueError, match=r"baseline: expected shape \(256,\).*got \(255,\)"):
        arm_response(np.zeros((4, 256)), np.zeros(255))


def test_trace_from_frames_uses_first_frames_as_baseline():
    raw, base = _arm_frames()
    times = np.arange(len(raw)) / 50
    tr = trace_from_frames({"right_arm": raw}, times, events=EVENTS, label="demo")
    np.testing.assert_allclose(tr.y, arm_response(raw, base))
    assert tr.y[:20].max() == 0.0 and tr.y[-1] > 4.0  # the offsets cancel; the press shows
    shifted = trace_from_frames({"right_arm": raw + 7}, times)  # a constant offset cancels too
    np.testing.assert_allclose(shifted.y, tr.y)
    assert tr.events[0] == (1.0, "handover") and tr.label == "demo"
    late = trace_from_frames({"right_arm": raw}, times, baseline_frames=40)  # press in baseline
    assert late.y[-1] < tr.y[-1]
    with pytest.raises(KeyError, match="left_arm"):
        trace_from_frames({"right_arm": raw}, times, device="left_arm")
    with pytest.raises(ValueError, match="times"):
        trace_from_frames({"right_arm": raw}, times[:-1])


def test_rollout_npz_round_trip(tmp_path):
    raw, base = _arm_frames()
    time = np.arange(len(raw)) / 100
    path = tmp_path / "episode_7.npz"
    np.savez_compressed(path, time=time, **{"tactile.right_arm": raw,
                                            "tactile.torso": np.zeros_like(raw)},
                        events=json.dumps(EVENTS), label="Uni-VLaT")  # the documented format
    tr = trace_from_rollout(path)
    assert tr.label == "Uni-VLaT"
    assert tr.events == [(t, n) for t, n in EVENTS]
    np.testing.assert_allclose(tr.time, time)
    np.testing.assert_allclose(tr.y, arm_response(raw, base))

    bare = tmp_path / "episode_8.npz"
    np.savez(bare, time=time, **{"tactile.right_arm": raw})  # no events, no label
    tr = trace_from_rollout(bare)
    assert tr.label == "episode_8" and tr.events == []

    out = write_rollout(tmp_path / "w.npz", time, {"right_arm": raw}, EVENTS[::-1], "x")
    rec = read_rollout(out)
    assert rec.label == "x" and rec.events == [(t, n) for t, n in EVENTS]  # sorted by time
    np.testing.assert_array_equal(rec.frames["right_arm"], raw)
    assert not list(tmp_path.glob(".*tmp*"))


def _write_dataset(root, episodes: list[np.ndarray], fps: int = 50):
    from univlat.data.lerobot_writer import LeRobotWriter

    feats = {"observation.state": {"dtype": "float32", "shape": [4], "names": None},
             "observation.tactile.right_arm": {"dtype": "uint8", "shape": [256], "names": None}}
    w = LeRobotWriter(root, fps=fps, features=feats)
    for raw in episodes:
        w.add_episode({"observation.state": np.zeros((len(raw), 4), np.float32),
                       "observation.tactile.right_arm": raw}, task="basket")
    return w.finalize()


def test_dataset_round_trip(tmp_path):
    pytest.importorskip("pyarrow")
    (a, _), (b, base_b) = _arm_frames(40, seed=1), _arm_frames(60, seed=2)
    root = _write_dataset(tmp_path / "basket", [a, b])
    tr = trace_from_dataset(root, 1)
    np.testing.assert_allclose(tr.time, np.arange(60) / 50, atol=1e-6)
    np.testing.assert_allclose(tr.y, arm_response(b, base_b))
    assert tr.events == [] and "basket" in tr.label  # no sim_recording.json: no events

    given = trace_from_dataset(root, 1, events=EVENTS[:1], label="demo 1")
    assert given.events == [(1.0, "handover")] and given.label == "demo 1"

    meta = {"task": "basket", "episode_events": [EVENTS[:2], EVENTS]}
    (root / "meta" / "sim_recording.json").write_text(json.dumps(meta))
    assert trace_from_dataset(root, 1).events == [(t, n) for t, n in EVENTS]
    assert dataset_events(root, 0) == [(1.0, "handover"), (2.0, "place:bowl")]
    assert dataset_events(root, 5) == []
    with pytest.raises(IndexError, match="episode 2"):
        trace_from_dataset(root, 2)
    with pytest.raises(KeyError, match="left_arm"):
        trace_from_dataset(root, 0, device="left_arm")


def _step_trace() -> ContactTrace:
    t = np.arange(0, 10, 0.5)
    y = np.where(t < 4, 1.0, np.where(t < 7, 3.0, 5.0))
    return ContactTrace("s", t, y, [(1.0, "handover"), (4.0, "place:bowl"), (7.0, "place:box"),
                                    (9.0, "remove")])


def test_summarise_by_hand():
    s = summarise(_step_trace())
    assert s["before_first_place"] == pytest.approx(1.0)
    assert s["after_place_1"] == pytest.approx(3.0)  # [4, 6): all 3
    assert s["after_place_2"] == pytest.approx(5.0)
    assert s["place_1"] == "bowl" and s["place_2"] == "box" and s["placements"] == 2
    assert s["mean"] == pytest.approx((8 * 1 + 6 * 3 + 6 * 5) / 20)
    none = summarise(ContactTrace("n", np.arange(3.0), np.ones(3)))
    assert none["placements"] == 0 and none["before_first_place"] is None


def test_align_and_plot(tmp_path):
    from PIL import Image

    a = _step_trace()
    b = ContactTrace("late", a.time + 2.0, a.y * 0.5, [(t + 2.0, n) for t, n in a.events])
    aligned = b.aligned("handover")
    assert aligned.event_time("handover") == 0.0 and aligned.time[0] == pytest.approx(-1.0)
    assert aligned.event_time("place") == pytest.approx(3.0)
    for align in (None, "handover"):
        path = plot_contact_dynamics([a, b], tmp_path / f"contact_{align}.png", align_to=align)
        assert path.stat().st_size > 5000
        with Image.open(path) as im:
            assert im.format == "PNG" and im.width >= 600 and im.height >= 300
    assert not list(tmp_path.glob(".*tmp*"))
    with pytest.raises(KeyError, match="no event 'lift'"):
        plot_contact_dynamics([a], tmp_path / "x.png", align_to="lift")


def test_contact_command_names_the_task_and_writes_into_a_directory(tmp_path, monkeypatch,
                                                                    capsys):
    """`univlat contact DATASET@0 --out DIR`: the figure goes inside DIR as contact_<task>.png
    (not an extension-less file at DIR), titled by the recording's task and the device its
    contact story is told on (the torso for Back-Tap, the right sleeve otherwise)."""
    pytest.importorskip("pyarrow")
    import univlat.eval.contact as C
    from univlat.cli import main
    from univlat.data.lerobot_writer import LeRobotWriter

    seen = {}
    real = C.plot_contact_dynamics

    def spy(traces, path, title="", align_to=None):
        seen["title"], seen["y"] = title, traces[0].y
        return real(traces, path, title=title, align_to=align_to)

    monkeypatch.setattr(C, "plot_contact_dynamics", spy)
    torso, base = _arm_frames(60, seed=3)  # any 256-channel device
    root = tmp_path / "bt"
    w = LeRobotWriter(root, fps=50, features={
        "observation.tactile.torso": {"dtype": "uint8", "shape": [256], "names": None},
        "observation.tactile.right_arm": {"dtype": "uint8", "shape": [256], "names": None}})
    w.add_episode({"observation.tactile.torso": torso,
                   "observation.tactile.right_arm": np.full_like(torso, 7)}, task="walk")
    w.finalize()
    (root / "meta" / "sim_recording.json").write_text(json.dumps({"task": "backtap"}))
    assert main(["contact", f"{root}@0", "--out", str(tmp_path / "figs")]) == 0
    assert (tmp_path / "figs" / "contact_backtap.png").is_file()
    assert seen["title"] == "Back-Tap Walking contact dynamics (torso)"
    np.testing.assert_allclose(seen["y"], arm_response(torso, base))  # the torso, not the arm
    assert main(["contact", f"{root}@0", "--device", "right_arm", "--out",
                 str(tmp_path / "arm.png")]) == 0
    assert (tmp_path / "arm.png").is_file() and seen["y"].max() == 0.0
    # a rollout trace says its task too; sources from different tasks get a neutral title
    npz = write_rollout(tmp_path / "r.npz", np.arange(60) / 100, {"right_arm": torso},
                        EVENTS, task="basket")
    assert main(["contact", str(npz), "--out", str(tmp_path / "figs/")]) == 0
    assert seen["title"] == "Basket Loading contact dynamics (right arm)"
    assert (tmp_path / "figs" / "contact_basket.png").is_file()
    plain = write_rollout(tmp_path / "p.npz", np.arange(60) / 100, {"right_arm": torso})
    assert main(["contact", str(npz), str(plain), "--out", str(tmp_path / "two.png")]) == 0
    assert seen["title"] == "Contact dynamics (right arm)"
    capsys.readouterr()


def test_the_report_plots_each_task_on_the_sleeve_or_torso_that_it_presses(tmp_path,
                                                                         monkeypatch):
    """Sweeping presses the left forearm (the right arm is held clear) and Hugging's chest
    meets the person first: a right-sleeve curve of those rollouts would be sensor noise."""
    from univlat.eval import contact, report

    raw, _ = _arm_frames()
    quiet = np.full_like(raw, 10)
    time = np.arange(len(raw)) / 100
    traces = {("sweeping", "univlat"): write_rollout(
                  tmp_path / "s.npz", time, {"left_arm": raw, "right_arm": quiet,
                                             "torso": quiet}),
              ("hugging", "univlat"): write_rollout(
                  tmp_path / "h.npz", time, {"left_arm": quiet, "right_arm": quiet,
                                             "torso": raw}),
              ("basket", "univlat"): write_rollout(
                  tmp_path / "b.npz", time, {"left_arm": quiet, "right_arm": raw,
                                             "torso": quiet})}
    drawn = {}
    monkeypatch.setattr(contact, "plot_contact_dynamics",
                        lambda curves, path, **kw: drawn.setdefault(path.stem, curves) and path)
    report.contact_figures(traces, tmp_path)
    for task in ("sweeping", "hugging", "basket"):
        (curve,) = drawn[f"contact_{task}"]
        assert curve.y.max() > 1.0, task  # the press, not the flat untouched skin
