"""`univlat report` renders tables and figures from a small results file written here."""

from __future__ import annotations

import json

import numpy as np
from PIL import Image

from univlat.cli import main
from univlat.data.rollout_trace import write_rollout


def _trace(path, seed: int, loaded: bool):
    rng = np.random.default_rng(seed)
    t = np.arange(300) / 100
    frames = {d: rng.integers(8, 12, (300, 256)).astype(np.uint8)
              for d in ("torso", "left_arm", "right_arm")}
    if loaded:
        frames["right_arm"][150:, :64] = 60  # the forearm squeezes the basket after a load
    write_rollout(path, t, frames, events=[[0.5, "handover"], [1.5, "place:bowl"]])
    return str(path)


def test_report_from_a_results_file(tmp_path, capsys):
    rows = []
    for variant, k, backbone in (("no_tactile", 3, "embedded"), ("univlat", 8, "embedded"),
                                 ("diffusion_policy", 0, "scratch")):
        for task in ("basket", "cleanup"):
            for i in range(10):
                r = {"task": task, "variant": variant, "backbone": backbone, "seed": 42,
                     "episode": 100000 + i, "success": i < k, "reason": "ok",
                     "chunks": 8, "chunks_rejected": 4 if variant == "diffusion_policy" else 0}
                if task == "cleanup":
                    r["stages"] = {"sweep": i < k + 1, "lift": i < k, "carry": i < k}
                if task == "basket" and i == 0:
                    r["trace"] = _trace(tmp_path / f"{variant}.npz", i, variant == "univlat")
                rows.append(r)
    results = tmp_path / "results.jsonl"
    results.write_text("".join(json.dumps(r) + "\n" for r in rows))
    out = tmp_path / "report"
    assert main(["report", str(results), "--out", str(out)]) == 0
    text = (out / "report.md").read_text()
    assert "| Basket Loading | 30 % (3/10) [11-60] | 80 % (8/10) [49-94] |" in text
    assert "| **Avg.** | 30.0 % (N=20) [15-52] | 80.0 % (N=20) [58-92] |" in text
    assert "Avg. w/o Back-Tap" not in text  # no Back-Tap rollouts: it would repeat Avg.
    assert "## Composed Cleanup stage score" in text and "| Uni-VLaT | 83.3 |" in text
    assert "| Diffusion Policy (scratch) | scratch | 0 % (0/10) [0-28] | 40/80 (50.0 %) |" \
        in text
    for name in ("success.png", "cross_backbone.png", "contact_basket.png",
                 "bodymap_basket_univlat.png"):
        img = Image.open(out / name)
        assert img.size[0] > 200 and img.size[1] > 100, name
    assert "success.png" in capsys.readouterr().out
    assert "Training-seed spread" not in text  # one training seed per cell

    rows += [{**r, "seed": 43, "success": r["episode"] < 100005} for r in rows
             if r["task"] == "basket" and r["variant"] == "univlat"]
    results.write_text("".join(json.dumps(r) + "\n" for r in rows))
    text = (out / "report.md").read_text() if main(
        ["report", str(results), "--out", str(out), "--no-figures"]) == 0 else ""
    assert "## Training-seed spread" in text
    assert "| Basket Loading | Uni-VLaT | 8/10 | 5/10 | 65 % (13/20) [43-82] | 30 pts |" in text


def test_a_report_without_traces_says_why_and_back_tap_gets_its_contact_plot(tmp_path):
    """The bench's results keep traces of a few rollouts: the report draws Back-Tap's torso
    response and body maps from them; results with no trace get a line saying why there are
    no such figures."""
    from univlat.eval.report import write_report

    rng = np.random.default_rng(0)
    torso = rng.integers(8, 12, (300, 256)).astype(np.uint8)
    torso[100:200, 40:80] = 70  # the palm on the back
    frames = {"torso": torso, "left_arm": np.full((300, 256), 9, np.uint8),
              "right_arm": np.full((300, 256), 9, np.uint8)}
    trace = write_rollout(tmp_path / "bt.npz", np.arange(300) / 100, frames,
                          events=[[1.0, "press"], [2.0, "release"]], task="backtap")
    rows = [{"task": "backtap", "variant": v, "seed": 42, "episode": 100000 + i,
             "success": i < 5, "reason": "ok", **({"trace": str(trace)} if i == 0 else {})}
            for v in ("no_tactile", "univlat") for i in range(4)]
    results = tmp_path / "results.jsonl"
    results.write_text("".join(json.dumps(r) + "\n" for r in rows))
    text = write_report([results], tmp_path / "with").read_text()
    assert "![contact_backtap](contact_backtap.png)" in text
    assert (tmp_path / "with" / "bodymap_backtap_univlat.png").is_file()
    assert "kept its skin trace" not in text
    bare = tmp_path / "bare.jsonl"
    bare.write_text("".join(json.dumps({k: v for k, v in r.items() if k != "trace"}) + "\n"
                            for r in rows))
    text = write_report([bare], tmp_path / "without").read_text()
    assert "contact_backtap" not in text and "No rollout in these results kept its skin trace" \
        in text


def test_only_the_first_rollouts_of_a_cell_keep_traces():
    from univlat.sim.evaluate import EVAL_SEED, EvalSettings, _traced

    s = EvalSettings(traces=True, trace_first=2, seeds=(EVAL_SEED + 3, EVAL_SEED + 1))
    assert [_traced(seed, s) for seed in s.episode_seeds()] == [False, True]
    assert _traced(EVAL_SEED + 9, EvalSettings(traces=True))  # None: every rollout


def test_the_figures_show_a_rollout_that_was_touched(tmp_path):
    """A variant's body map and contact curve come from its lowest-numbered traced rollout
    in which the skin was pressed; an untouched one (a policy that never reached the table)
    only when no traced rollout was touched."""
    from univlat.eval.report import _first_traces

    rng = np.random.default_rng(1)

    def trace(name, pressed):
        arm = rng.integers(8, 12, (300, 256)).astype(np.uint8)
        if pressed:
            arm[150:250, :30] = 60
        return write_rollout(tmp_path / name, np.arange(300) / 100,
                             {"right_arm": arm, "torso": np.full((300, 112), 9, np.uint8)})

    untouched, touched, later = trace("e0.npz", False), trace("e1.npz", True), trace("e2.npz", True)
    rows = [{"task": "sweeping", "variant": "univlat", "episode": e, "trace": str(p)}
            for e, p in ((100000, untouched), (100002, later), (100001, touched))]
    rows += [{"task": "sweeping", "variant": "no_tactile", "episode": 100000,
              "trace": str(untouched)}]
    assert _first_traces(rows) == {("sweeping", "univlat"): touched,
                                   ("sweeping", "no_tactile"): untouched}


def test_figures_of_cells_whose_traces_are_elsewhere_are_kept_not_redrawn_partially(tmp_path):
    """A results file copied without its run folder (the committed reference result, redrawn
    on another machine): a cell whose traces are gone keeps its earlier body map, and its
    task's contact figure is not redrawn from the other cells alone; the report says so."""
    from univlat.eval.report import write_report

    here = _trace(tmp_path / "here.npz", 0, True)
    rows = [{"task": "basket", "variant": v, "seed": 42, "episode": 100000, "success": True,
             "reason": "ok", "trace": str(p)}
            for v, p in (("no_tactile", here), ("univlat", tmp_path / "gone" / "e.npz"))]
    results = tmp_path / "results.jsonl"
    results.write_text("".join(json.dumps(r) + "\n" for r in rows))
    out = tmp_path / "report"
    out.mkdir()
    earlier = {n: b"earlier drawing " + n.encode()
               for n in ("contact_basket.png", "bodymap_basket_univlat.png")}
    for name, data in earlier.items():
        (out / name).write_bytes(data)
    text = write_report([results], out).read_text()
    for name, data in earlier.items():
        assert (out / name).read_bytes() == data, name  # kept as it was
        assert f"({name})" in text, name
    assert (out / "bodymap_basket_no_tactile.png").is_file()  # its trace is here: drawn
    assert "traces of 1 cell are not on this machine (Basket Loading / Uni-VLaT)" in text
    assert "No rollout in these results kept its skin trace" not in text

    (out / "contact_basket.png").unlink()  # no earlier drawing: drawn from what is here
    text = write_report([results], out).read_text()
    assert Image.open(out / "contact_basket.png").size[0] > 200
    assert text.count("(contact_basket.png)") == 1
