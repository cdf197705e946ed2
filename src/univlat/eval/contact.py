"""Contact dynamics: the paper's right-arm tactile response y(t) and its Basket Loading figure.

    y(t) = (1/256) sum_c max(x_c(t) - 2, 0),   x_c = raw_c - baseline_c

`x_c` is the baseline-subtracted count of taxel c of the right sleeve (256 channels), 2 an extra
deadband against sensor noise; negative deviations contribute 0 through the max. y is an average
response in ADC units (arbitrary units), not a force.

Rollout trace files (`.npz`, one per episode) are in the format of `univlat.data.rollout_trace`;
`trace_from_rollout` turns one into a `ContactTrace`.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from univlat.data.rollout_trace import Event, Recording, normalise_events, read_rollout
from univlat.tactile.preprocess import estimate_baseline

log = logging.getLogger(__name__)

DATASET_PREFIX = "observation.tactile."  # LeRobot dataset keys
WINDOW_S = 2.0  # summarise: mean over this long after each placement


# ---------------------------------------------------------------------------------- response
def arm_response(raw: np.ndarray, baseline: np.ndarray, deadband: float = 2.0) -> np.ndarray:
    """y(t) of the paper from raw counts (T, C) and a per-channel baseline (C,); C = 256 for a
    JQ sleeve. Returns (T,) float64."""
    raw = np.asarray(raw)
    baseline = np.asarray(baseline)
    if raw.ndim != 2 or raw.shape[1] == 0:
        raise ValueError(f"raw: expected shape (T, C) (C = 256 for a sleeve), got {raw.shape}")
    if baseline.shape != (raw.shape[1],):
        raise ValueError(f"baseline: expected shape ({raw.shape[1]},) to match raw {raw.shape}, "
                         f"got {baseline.shape}")
    x = raw.astype(np.float64) - baseline.astype(np.float64)
    return np.maximum(x - float(deadband), 0.0).mean(axis=1)


# ---------------------------------------------------------------------------------- traces
@dataclass
class ContactTrace:
    """One rollout's or demonstration's y(t), with the task events to align it with."""

    label: str
    time: np.ndarray  # (T,) s
    y: np.ndarray  # (T,) a.u.
    events: list[Event] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.time = np.asarray(self.time, dtype=np.float64)
        self.y = np.asarray(self.y, dtype=np.float64)
        if self.time.ndim != 1 or self.y.shape != self.time.shape:
            raise ValueError(f"trace {self.label!r}: time and y must be (T,) of one length, got "
                             f"{self.time.shape} and {self.y.shape}")
        self.events = normalise_events(self.events)

    def event_time(self, name: str) -> float | None:
        """Time of the first event called `name` ('place' matches 'place:box'); None if none."""
        for t, n in self.events:
            if _matches(n, name):
                return t
        return None

    def aligned(self, name: str) -> ContactTrace:
        """The same trace with time shifted so the first `name` event is t = 0."""
        t0 = self.event_time(name)
        if t0 is None:
            raise KeyError(f"trace {self.label!r}: no event {name!r}; events are "
                           f"{[n for _, n in self.events]}")
        return ContactTrace(self.label, self.time - t0, self.y,
                            [(t - t0, n) for t, n in self.events])


def _matches(event: str, name: str) -> bool:
    return event == name or event.split(":", 1)[0] == name


def trace_from_frames(frames: dict[str, np.ndarray], times: np.ndarray, device: str = "right_arm",
                      baseline_frames: int = 10, events: Iterable = (), label: str = "",
                      deadband: float = 2.0) -> ContactTrace:
    """y(t) of one device, the baseline being the mean of the first `baseline_frames` frames
    (the garment's offsets change each time it is put on, so each episode gets its own)."""
    if device not in frames:
        raise KeyError(f"frames: no device {device!r}; have {sorted(frames)}")
    raw = np.asarray(frames[device])
    times = np.asarray(times, dtype=np.float64)
    if times.shape != (len(raw),):
        raise ValueError(f"times: expected shape ({len(raw)},) to match frames[{device!r}] "
                         f"{raw.shape}, got {times.shape}")
    y = arm_response(raw, estimate_baseline(raw, baseline_frames), deadband)
    return ContactTrace(label or device, times, y, list(events))


# ---------------------------------------------------------------------------------- recordings
#: the skin device whose response tells a task's contact story: the paper plots the right
#: sleeve for Basket Loading; Back-Tap's touches land on the back; Sweeping and Cleanup sweep
#: with the left forearm (the right arm held clear); in Hugging the chest meets the person
#: first (the embrace then shows on both sleeves)
CONTACT_DEVICES = {"backtap": "torso", "sweeping": "left_arm", "cleanup": "left_arm",
                   "hugging": "torso"}


def contact_device(task: str | None) -> str:
    return CONTACT_DEVICES.get(task or "", "right_arm")


def source_task(source: str | Path) -> str | None:
    """The simulator task of a rollout trace (its `task` array) or of a recorded dataset
    (`meta/sim_recording.json`); None when it does not say."""
    from univlat.data.report import recorded_task

    path = Path(source)
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as data:
            return str(data["task"]) if "task" in data.files else None
    return recorded_task(path)


def figure_path(out: str | Path, stem: str) -> Path:
    """`out` as given when it names a file; inside it, as `<stem>.png`, when it is a
    directory (existing, or written with a trailing slash or without a suffix)."""
    text, path = str(out), Path(out)
    if path.is_dir() or text.endswith(("/", "\\")) or not path.suffix:
        return path / f"{stem}.png"
    return path


def dataset_events(root: str | Path, episode: int) -> list[Event]:
    """Task events of a recorded dataset's episode (`meta/sim_recording.json`); [] if the
    dataset has none (a real-robot recording, or one made before events were logged)."""
    meta = Path(root) / "meta" / "sim_recording.json"
    if not meta.is_file():
        return []
    try:
        rec = json.loads(meta.read_text())
    except json.JSONDecodeError as err:
        log.warning("%s: not valid JSON (%s); no events", meta, err)
        return []
    per_episode = rec.get("episode_events")
    if per_episode is None:  # older layout: events inside each kept-episode record
        per_episode = [e.get("events", []) for e in rec.get("episodes", [])]
    if episode >= len(per_episode):
        return []
    return normalise_events(per_episode[episode])


def read_dataset_episode(root: str | Path, episode: int,
                         devices: Sequence[str] | None = None,
                         events: Iterable | None = None) -> Recording:
    """Raw skin frames of a LeRobot dataset episode (position `episode` in its episode list);
    `events` None -> those of `meta/sim_recording.json`, if any."""
    from univlat.data.lerobot import LeRobotDataset

    ds = LeRobotDataset(root)
    if not 0 <= episode < len(ds.episodes):
        raise IndexError(f"{root}: episode {episode} out of range; it has {len(ds.episodes)}")
    have = [k[len(DATASET_PREFIX):] for k in ds.features if k.startswith(DATASET_PREFIX)]
    devices = list(devices) if devices is not None else have
    missing = sorted(set(devices) - set(have))
    if missing:
        raise KeyError(f"{root}: no tactile feature for {missing}; it has {have}")
    arrays = ds.load_episode(episode, [*(DATASET_PREFIX + d for d in devices), "timestamp"])
    frames = {d: arrays[DATASET_PREFIX + d] for d in devices}
    evs = dataset_events(root, episode) if events is None else normalise_events(events)
    label = f"{Path(root).name} ep {ds.episodes[episode].index}"
    return Recording(label, arrays["timestamp"].astype(np.float64), frames, evs)


def trace_from_dataset(root: str | Path, episode: int, device: str = "right_arm",
                       baseline_frames: int = 10, events: Iterable | None = None,
                       label: str = "", deadband: float = 2.0) -> ContactTrace:
    """y(t) of a dataset episode's `observation.tactile.<device>`, on its `timestamp`s."""
    rec = read_dataset_episode(root, episode, [device], events)
    return trace_from_frames(rec.frames, rec.time, device, baseline_frames, rec.events,
                             label or rec.label, deadband)


def trace_from_rollout(npz_path: str | Path, device: str = "right_arm",
                       baseline_frames: int = 10, label: str = "",
                       deadband: float = 2.0) -> ContactTrace:
    """y(t) of a rollout trace file (format in the module docstring)."""
    rec = read_rollout(npz_path)
    return trace_from_frames(rec.frames, rec.time, device, baseline_frames, rec.events,
                             label or rec.label, deadband)


# ---------------------------------------------------------------------------------- summary
def _mean(y: np.ndarray) -> float | None:
    return float(y.mean()) if y.size else None


def summarise(trace: ContactTrace, window_s: float = WINDOW_S) -> dict:
    """Numbers for a table: mean y over the whole trace, before the first placement, and over
    the `window_s` after each placement (`after_place_<k>`, k from 1); None where no sample."""
    t, y = trace.time, trace.y
    places = [(te, n) for te, n in trace.events if _matches(n, "place")]
    first = places[0][0] if places else None
    out: dict = {"label": trace.label, "mean": _mean(y),
                 "max": float(y.max()) if y.size else None,
                 "before_first_place": _mean(y[t < first]) if first is not None else None,
                 "placements": len(places)}
    for k, (te, name) in enumerate(places, start=1):
        out[f"after_place_{k}"] = _mean(y[(t >= te) & (t < te + window_s)])
        out[f"place_{k}"] = name.split(":", 1)[-1]
    return out


# ---------------------------------------------------------------------------------- figure
def new_figure(**kwargs):
    """A matplotlib Figure on its own Agg canvas: drawn to files, never a display, and no
    pyplot state (a caller's backend and open figures are left alone)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(**kwargs)
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig, path: str | Path, dpi: int = 120) -> Path:
    """savefig to a temporary file then rename, so a reader never sees half a PNG."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix or '.png'}")
    fig.savefig(tmp, dpi=dpi, format=(path.suffix.lstrip(".") or "png"))
    os.replace(tmp, path)
    return path


def event_label(name: str) -> str:
    """Compact event text: 'place:box' -> 'box', 'handover', 'remove'."""
    return name.split(":", 1)[1] if name.startswith("place:") else name


def _event_style(name: str) -> dict:
    if name.startswith("place"):
        return {"linestyle": "--", "linewidth": 0.8}
    return {"linestyle": "--", "linewidth": 1.3}


def _draw_events(ax, traces: list[ContactTrace], colors: list) -> None:
    """Dashed lines at events; one grey line where all traces share an event, else per trace
    in the trace's colour."""
    owners: dict[Event, list[int]] = {}
    for i, tr in enumerate(traces):
        for e in tr.events:
            owners.setdefault((round(e[0], 3), e[1]), []).append(i)
    trans = ax.get_xaxis_transform()
    for (t, name), who in owners.items():
        color = "0.35" if len(set(who)) == len(traces) else colors[who[0]]
        ax.axvline(t, color=color, alpha=0.8, **_event_style(name))
        ax.text(t, 0.98, event_label(name), transform=trans, rotation=90, fontsize=7,
                ha="right", va="top", color=color)


def plot_contact_dynamics(traces: Sequence[ContactTrace], path: str | Path,
                          title: str = "Contact dynamics",
                          align_to: str | None = None) -> Path:
    """One PNG like the paper's figure: y(t) per trace with the task events as dashed lines;
    `align_to` (e.g. 'handover') puts each trace's first such event at t = 0."""
    if not traces:
        raise ValueError("plot_contact_dynamics: no traces")
    traces = [tr.aligned(align_to) for tr in traces] if align_to else list(traces)
    fig = new_figure(figsize=(8.0, 3.6), layout="constrained")
    ax = fig.subplots()
    lines = [ax.plot(tr.time, tr.y, linewidth=1.2, label=tr.label)[0] for tr in traces]
    _draw_events(ax, traces, [ln.get_color() for ln in lines])
    ax.set_xlabel(f"time from {align_to} (s)" if align_to else "time (s)")
    ax.set_ylabel("tactile response (a.u.)")
    ax.set_title(title)
    ax.set_ylim(bottom=0.0)
    ax.grid(alpha=0.25, linewidth=0.5)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    out = save_figure(fig, path)
    log.info("contact dynamics of %d trace(s) -> %s", len(traces), out)
    return out
