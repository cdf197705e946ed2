"""The skin as a body map over time: where on the G1 touch happened, and when.

Counts go through the one preprocessing path (`TactilePreprocessor.region_grids`: baseline,
deadband, region gather), so a map shows what the encoder is fed before its per-region scale.
Patches keep every taxel; a sleeve keeps its axial profile (mean around the arm), shoulder at
row 0 to wrist at row 15, so an arm shows where along it contact is.

The schematic is a front and a back view of the robot side by side, in the layout's grid
conventions (`univlat.sim.skin`): patch rows top to bottom, columns along the robot's +y (its
right to its left), so columns run left to right seen from the front and right to left seen
from the back; the shoulder strips (on the garment's top face) are drawn along the top edge of
the back view; each sleeve is a strip of axial cells along its arm, in both views (it wraps
around the arm). One colormap and one fixed scale (0..`VMAX` counts) for every frame, so maps
compare across time and episodes. Regions a layout adds beyond the JQ garment's eight are drawn
in a row under the figure.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np

from univlat.data.rollout_trace import Event, normalise_events, read_rollout
from univlat.eval.contact import event_label, new_figure, read_dataset_episode, save_figure
from univlat.tactile.layout import Region, SkinLayout, jq_garment
from univlat.tactile.preprocess import (
    TactilePreprocessor,
    estimate_baseline,
    latest_sample_index,
    pool_sleeve,
)

log = logging.getLogger(__name__)

CMAP = "YlOrRd"
VMAX = 60.0  # counts: the fixed top of every map's colour scale
MAX_PANELS = 24
PANELS_PER_ROW = 6
BACK_DX = 17.0  # x offset of the back view
ARM_W, ARM_CELL_H, ELBOW_GAP = 1.6, 0.8, 0.25
VIDEO_CODECS = ("libx264", "mpeg4")

Grids = dict[str, np.ndarray]  # region -> (T, rows, cols) patches, (T, axial) sleeves


@dataclass(frozen=True)
class _Place:
    """Top-left corner of a region's grid in one view (cell units, y up)."""

    view: str
    x: float
    y: float
    mirror: bool = False  # columns right to left (the back view)


# the JQ garment's regions; sleeves get one place per view
PLACES: dict[str, tuple[_Place, ...]] = {
    "chest": (_Place("front", 1.0, 11.2),),
    "left_shoulder": (_Place("back", 0.6, 12.9),),
    "right_shoulder": (_Place("back", 5.4, 12.9),),
    "left_upper_back": (_Place("back", 0.8, 11.4, True),),
    "right_upper_back": (_Place("back", 5.2, 11.4, True),),
    "central_back": (_Place("back", 1.0, 9.0, True),),
    "right_arm": (_Place("front", -2.2, 12.0), _Place("back", 10.6, 12.0)),
    "left_arm": (_Place("front", 10.6, 12.0), _Place("back", -2.2, 12.0)),
}
SHORT = {"chest": "chest", "central_back": "central back", "left_upper_back": "L upper\nback",
         "right_upper_back": "R upper\nback", "left_shoulder": "L sh.", "right_shoulder": "R sh.",
         "left_arm": "L arm", "right_arm": "R arm"}


# ---------------------------------------------------------------------------------- numbers
def region_intensity(frames: dict[str, np.ndarray], layout: SkinLayout | None = None,
                     baseline: dict[str, np.ndarray] | None = None, baseline_frames: int = 10,
                     **preprocessor_kwargs) -> Grids:
    """Corrected counts per region and time step: patches (T, rows, cols), sleeves (T, axial)
    pooled around the arm. `baseline` None -> per device, the mean of the first
    `baseline_frames` frames; `preprocessor_kwargs` go to `TactilePreprocessor` (deadband)."""
    layout = layout or jq_garment()
    pre = TactilePreprocessor(layout, **preprocessor_kwargs)
    frames = {d: np.asarray(f) for d, f in frames.items()}
    pre.check(frames)
    if baseline is None:
        baseline = {d: estimate_baseline(frames[d], baseline_frames) for d in layout.device_names}
    grids = pre.region_grids(frames, baseline)
    return {r.name: np.asarray(pool_sleeve(g) if r.kind == "sleeve" else g)
            for r, g in zip(layout.regions, grids, strict=True)}


def region_means(grids: Grids, layout: SkinLayout) -> np.ndarray:
    """(R, T): mean corrected count of each region at each time step, in layout order."""
    return np.stack([grids[r.name].reshape(len(grids[r.name]), -1).mean(axis=1)
                     for r in layout.regions])


def grids_at(grids: Grids, i: int) -> Grids:
    """The maps of time step `i`."""
    return {name: g[i] for name, g in grids.items()}


# ---------------------------------------------------------------------------------- drawing
def _cells(region: Region, place: _Place, dx: float, size: float = 1.0) -> list[tuple]:
    """(x, y, w, h) of each value of the region's map, in row-major order."""
    if region.kind == "sleeve":
        axial = region.grid[0]
        half = axial // 2
        return [(place.x + dx, place.y - (i + 1) * ARM_CELL_H - (ELBOW_GAP if i >= half else 0),
                 ARM_W, ARM_CELL_H) for i in range(axial)]
    rows, cols = region.grid
    out = []
    for r in range(rows):
        for c in range(cols):
            cx = cols - 1 - c if place.mirror else c
            out.append((place.x + dx + cx * size, place.y - (r + 1) * size, size, size))
    return out


def _places(layout: SkinLayout) -> dict[str, list[tuple[_Place, float, float]]]:
    """Region -> [(place, x offset, cell size)]; regions unknown to the schematic go in a row
    under the figure."""
    out: dict[str, list] = {}
    cursor = -2.2
    for r in layout.regions:
        if r.name in PLACES:
            out[r.name] = [(p, BACK_DX if p.view == "back" else 0.0, 1.0) for p in PLACES[r.name]]
            continue
        size = 0.5
        width = ARM_W if r.kind == "sleeve" else r.grid[1] * size
        out[r.name] = [(_Place("extra", cursor, -5.0), 0.0, size)]
        cursor += width + 1.0
    return out


def cell_rects(layout: SkinLayout) -> dict[str, list[np.ndarray]]:
    """Region -> one (n, 4) array of cell rectangles (x, y, w, h; y up, cell units) per place
    the schematic draws it, cells in row-major order (a sleeve: its axial cells): the body
    map's geometry for other viewers (rerun)."""
    return {r.name: [np.asarray(_cells(r, place, dx, size), np.float32)
                     for place, dx, size in _places(layout)[r.name]] for r in layout.regions}


OUTLINE_BOXES = tuple((dx + x, y, w, h) for dx in (0.0, BACK_DX)
                      for x, y, w, h in ((0.0, 0.0, 10.0, 12.4), (1.3, -2.6, 3.0, 2.4),
                                         (5.7, -2.6, 3.0, 2.4)))  # torsos and legs
OUTLINE_HEADS = ((5.0, 14.3), (BACK_DX + 5.0, 14.3))  # centres, radius 1.4


def _values(grid: np.ndarray, region: Region) -> np.ndarray:
    """One region's map at one time, flat in cell order; a full sleeve grid is pooled."""
    g = np.asarray(grid, dtype=np.float64)
    if region.kind == "sleeve" and g.ndim == 2:
        g = g.mean(axis=-1)
    want = region.grid[0] if region.kind == "sleeve" else region.grid[0] * region.grid[1]
    if g.size != want:
        raise ValueError(f"region {region.name!r}: expected {want} values (grid "
                         f"{region.grid}, {region.kind}), got shape {g.shape}")
    return g.ravel()


def _outline(ax) -> None:
    """Torso, head and leg stubs of both views, in light grey under the cells."""
    from matplotlib.patches import Circle, FancyBboxPatch, Rectangle

    style = {"facecolor": "0.93", "edgecolor": "0.55", "linewidth": 0.6, "zorder": 0}
    for k, (x, y, w, h) in enumerate(OUTLINE_BOXES):
        if k % 3 == 0:  # the torso, rounded
            ax.add_patch(FancyBboxPatch((x, y), w, h, boxstyle="round,pad=0.2", **style))
        else:
            ax.add_patch(Rectangle((x, y), w, h, **style))
    for cx, cy in OUTLINE_HEADS:
        ax.add_patch(Circle((cx, cy), 1.4, **style))
    for dx, name in ((0.0, "front"), (BACK_DX, "back")):
        ax.text(dx + 5.0, -3.4, name, ha="center", va="top", fontsize=7, color="0.3")


def render_body_map(grids_at_t: Grids, layout: SkinLayout | None, ax, vmax: float = VMAX,
                    cmap: str = CMAP, labels: bool = True) -> dict[str, list]:
    """Draw one body map on `ax` (patches as cell grids, sleeves as axial strips, fixed scale
    0..`vmax` counts); returns region -> its cell collections, for `update_body_map`."""
    from matplotlib import patheffects
    from matplotlib.collections import PatchCollection
    from matplotlib.colors import Normalize
    from matplotlib.patches import Rectangle

    layout = layout or jq_garment()
    _outline(ax)
    norm = Normalize(0.0, vmax, clip=True)
    artists: dict[str, list] = {}
    xs, ys = [-2.6, BACK_DX + 12.6], [-3.9, 15.9]
    for region in layout.regions:
        if region.name not in grids_at_t:
            raise KeyError(f"body map: no values for region {region.name!r}; have "
                           f"{sorted(grids_at_t)}")
        values = _values(grids_at_t[region.name], region)
        artists[region.name] = []
        for place, dx, size in _places(layout)[region.name]:
            cells = _cells(region, place, dx, size)
            coll = PatchCollection([Rectangle((x, y), w, h) for x, y, w, h in cells], cmap=cmap,
                                   norm=norm, edgecolor="0.6", linewidth=0.2, zorder=2)
            coll.set_array(values)
            ax.add_collection(coll)
            artists[region.name].append(coll)
            x0, y0 = min(c[0] for c in cells), min(c[1] for c in cells)
            x1, y1 = max(c[0] + c[2] for c in cells), max(c[1] + c[3] for c in cells)
            xs += [x0, x1]
            ys += [y0 - 1.2, y1]
            if labels:
                at = ((x0 + x1) / 2, y0 - 0.3) if region.kind == "sleeve" else (
                    (x0 + x1) / 2, (y0 + y1) / 2)
                ax.text(*at, SHORT.get(region.name, region.name), ha="center",
                        va="top" if region.kind == "sleeve" else "center", fontsize=5,
                        zorder=3, path_effects=[patheffects.withStroke(linewidth=1.5,
                                                                       foreground="white")])
    ax.set_xlim(min(xs) - 0.3, max(xs) + 0.3)
    ax.set_ylim(min(ys) - 0.3, max(ys) + 0.3)
    ax.set_aspect("equal")
    ax.axis("off")
    return artists


def update_body_map(artists: dict[str, list], grids_at_t: Grids, layout: SkinLayout) -> None:
    """New values into the cells `render_body_map` drew (a video frame without a redraw)."""
    for region in layout.regions:
        values = _values(grids_at_t[region.name], region)
        for coll in artists[region.name]:
            coll.set_array(values)


def _colorbar(fig, ax, vmax: float, cmap: str, label: str = "corrected count") -> None:
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    fig.colorbar(ScalarMappable(Normalize(0.0, vmax), cmap), ax=ax, label=label, shrink=0.8,
                 extend="max")


# ---------------------------------------------------------------------------------- strip
def _check_times(times: np.ndarray, n: int) -> np.ndarray:
    times = np.asarray(times, dtype=np.float64)
    if times.shape != (n,) or n == 0:
        raise ValueError(f"times: expected shape ({n},) matching the frames, got {times.shape}")
    return times


def panel_times(times: np.ndarray, every_s: float, max_panels: int = MAX_PANELS) -> np.ndarray:
    """Snapshot times t0, t0 + step, ... up to the last frame; the step grows past `every_s`
    when that would give more than `max_panels` panels."""
    if every_s <= 0:
        raise ValueError(f"every_s: expected > 0, got {every_s}")
    span = float(times[-1] - times[0])
    n = math.floor(span / every_s + 1e-9) + 1
    step = every_s * math.ceil(n / max_panels)
    if step != every_s:
        log.info("body map strip: %d panels at %.2f s; using one every %.2f s", n, every_s, step)
    return times[0] + step * np.arange(math.floor(span / step + 1e-9) + 1)


def _frame_events(events: list[Event], lo: float, hi: float) -> str:
    return ", ".join(event_label(n) for t, n in events if lo < t <= hi)


def _heat_map(fig, ax, means: np.ndarray, times: np.ndarray, layout: SkinLayout,
              marks: np.ndarray, events: list[Event], cmap: str) -> None:
    """Regions x time: mean corrected count per region over the whole episode."""
    R = len(layout.regions)
    top = max(float(means.max()), 1.0)
    half = float(np.median(np.diff(times))) / 2 if len(times) > 1 else 0.5  # cells centred
    im = ax.imshow(means, aspect="auto", cmap=cmap, vmin=0.0, vmax=top, interpolation="nearest",
                   extent=(times[0] - half, times[-1] + half, R - 0.5, -0.5))
    ax.set_yticks(range(R), [n.replace("_", " ") for n in layout.region_names], fontsize=7)
    ax.set_xlabel("time (s)")
    for t in marks:
        ax.axvline(t, color="0.5", linewidth=0.5, linestyle=":")
    trans = ax.get_xaxis_transform()
    for t, name in events:
        ax.axvline(t, color="0.15", linewidth=0.9, linestyle="--")
        ax.text(t, 1.01, event_label(name), transform=trans, rotation=90, fontsize=6,
                ha="center", va="bottom")
    fig.colorbar(im, ax=ax, label="region mean (counts)", shrink=0.9)


def body_map_strip(frames: dict[str, np.ndarray], times: np.ndarray, layout: SkinLayout | None,
                   path: str | Path, every_s: float = 1.0,
                   baseline: dict[str, np.ndarray] | None = None, *, events: Iterable = (),
                   title: str = "", vmax: float = VMAX, cmap: str = CMAP,
                   max_panels: int = MAX_PANELS) -> Path:
    """PNG: body maps every `every_s` (time-stamped, with the events since the last panel),
    over a regions x time heat map of the whole episode."""
    layout = layout or jq_garment()
    grids = region_intensity(frames, layout, baseline)
    times = _check_times(times, len(next(iter(grids.values()))))
    events = normalise_events(events)
    marks = panel_times(times, every_s, max_panels)
    idx, _ = latest_sample_index(times, marks)
    n = len(marks)
    ncols = min(n, PANELS_PER_ROW)
    nrows = math.ceil(n / ncols)
    heat_h = 0.28 * len(layout.regions) + 1.2
    fig = new_figure(figsize=(2.6 * ncols + 1.4, 2.3 * nrows + heat_h), layout="constrained")
    gs = fig.add_gridspec(nrows + 1, ncols, height_ratios=[2.3] * nrows + [heat_h])
    axes = []
    for k, (t, i) in enumerate(zip(marks, idx, strict=True)):
        ax = fig.add_subplot(gs[k // ncols, k % ncols])
        render_body_map(grids_at(grids, int(i)), layout, ax, vmax, cmap, labels=k == 0)
        happened = _frame_events(events, marks[k - 1] if k else -math.inf, t)
        ax.set_title(f"t = {t:.1f} s" + (f"  [{happened}]" if happened else ""), fontsize=8)
        axes.append(ax)
    _colorbar(fig, axes, vmax, cmap)
    _heat_map(fig, fig.add_subplot(gs[nrows, :]), region_means(grids, layout), times, layout,
              marks, events, cmap)
    if title:
        fig.suptitle(title, fontsize=10)
    out = save_figure(fig, path, dpi=110)
    log.info("body map strip, %d panels -> %s", n, out)
    return out


# ---------------------------------------------------------------------------------- video
def _av():
    try:
        import av
    except ImportError as err:
        raise ImportError("body_map_video needs PyAV (pip install av, or 'univlat[data]')") \
            from err
    return av


def _open_stream(container, fps: int, width: int, height: int):
    """The first H.264 / MPEG-4 encoder this FFmpeg build has."""
    errors = []
    for codec in VIDEO_CODECS:
        try:
            options = {"crf": "23"} if codec == "libx264" else {}
            stream = container.add_stream(codec, rate=fps, options=options)
        except Exception as err:  # PyAV raises codec-specific errors for a missing encoder
            errors.append(f"{codec}: {err}")
            continue
        if codec == "mpeg4":
            stream.bit_rate = 2_000_000
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        stream.time_base = Fraction(1, fps)
        return stream
    raise RuntimeError(f"body_map_video: no usable encoder among {VIDEO_CODECS} ({errors})")


def _grab(fig) -> np.ndarray:
    """The drawn figure as RGB, cropped to even width and height (yuv420p needs them)."""
    fig.canvas.draw()
    rgb = np.asarray(fig.canvas.buffer_rgba())[..., :3]
    h, w = rgb.shape[0] // 2 * 2, rgb.shape[1] // 2 * 2
    return np.ascontiguousarray(rgb[:h, :w])


def video_times(times: np.ndarray, fps: int) -> np.ndarray:
    """Frame times t0, t0 + 1/fps, ... up to the last sample: floor(span * fps) + 1 frames."""
    span = float(times[-1] - times[0])
    return times[0] + np.arange(math.floor(span * fps + 1e-9) + 1) / fps


def body_map_video(frames: dict[str, np.ndarray], times: np.ndarray, layout: SkinLayout | None,
                   path: str | Path, fps: int = 10,
                   baseline: dict[str, np.ndarray] | None = None, *, events: Iterable = (),
                   title: str = "", vmax: float = VMAX, cmap: str = CMAP) -> Path:
    """MP4 (H.264, else MPEG-4; yuv420p) of the body map at `fps`, each frame showing the
    latest skin sample; written to a temporary file and renamed."""
    av = _av()
    layout = layout or jq_garment()
    grids = region_intensity(frames, layout, baseline)
    times = _check_times(times, len(next(iter(grids.values()))))
    events = normalise_events(events)
    stamps = video_times(times, fps)
    idx, _ = latest_sample_index(times, stamps)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp.mp4")
    fig = new_figure(figsize=(6.4, 4.0), dpi=100, layout="constrained")
    ax = fig.subplots()
    try:
        artists = render_body_map(grids_at(grids, int(idx[0])), layout, ax, vmax, cmap)
        _colorbar(fig, ax, vmax, cmap)
        head = ax.set_title("", fontsize=9)
        fig.canvas.draw()
        fig.set_layout_engine("none")  # freeze the layout: every frame the same size
        with av.open(str(tmp), "w", format="mp4") as container:
            stream = None
            for k, (t, i) in enumerate(zip(stamps, idx, strict=True)):
                update_body_map(artists, grids_at(grids, int(i)), layout)
                recent = [event_label(n) for te, n in events if t - 1.0 < te <= t]
                stamp = [title, f"t = {t:.1f} s", f"[{', '.join(recent)}]" if recent else ""]
                head.set_text("   ".join(filter(None, stamp)))
                rgb = _grab(fig)
                if stream is None:
                    stream = _open_stream(container, fps, rgb.shape[1], rgb.shape[0])
                frame = av.VideoFrame.from_ndarray(rgb, format="rgb24")
                frame.pts = k
                container.mux(stream.encode(frame))
            container.mux(stream.encode())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    log.info("body map video, %d frames at %d fps -> %s", len(stamps), fps, path)
    return path


# ---------------------------------------------------------------------------------- files
def _write(frames: dict[str, np.ndarray], times: np.ndarray, events: list[Event], name: str,
           title: str, out_dir: str | Path, layout: SkinLayout, video: bool, every_s: float,
           fps: int) -> dict[str, Path]:
    out_dir = Path(out_dir)
    missing = [d for d in layout.device_names if d not in frames]
    if missing:
        raise KeyError(f"{title}: no skin frames for devices {missing}; have {sorted(frames)}")
    out = {"png": body_map_strip(frames, times, layout, out_dir / f"{name}_bodymap.png",
                                 every_s, events=events, title=title)}
    if video:
        out["mp4"] = body_map_video(frames, times, layout, out_dir / f"{name}_bodymap.mp4", fps,
                                    events=events, title=title)
    return out


def body_map_from_dataset(root: str | Path, episode: int, out_dir: str | Path,
                          layout: SkinLayout | None = None, video: bool = False,
                          every_s: float = 1.0, fps: int = 10,
                          events: Sequence | None = None) -> dict[str, Path]:
    """`<dataset>_ep<NNN>_bodymap.png` (and `.mp4` with `video`) of a LeRobot episode; events
    from `meta/sim_recording.json` unless given."""
    layout = layout or jq_garment()
    rec = read_dataset_episode(root, episode, layout.device_names, events)
    name = f"{Path(root).name}_ep{episode:03d}"
    return _write(rec.frames, rec.time, rec.events, name, rec.label, out_dir, layout, video,
                  every_s, fps)


def body_map_from_rollout(npz_path: str | Path, out_dir: str | Path,
                          layout: SkinLayout | None = None, video: bool = False,
                          every_s: float = 1.0, fps: int = 10) -> dict[str, Path]:
    """`<file stem>_bodymap.png` (and `.mp4` with `video`) of a rollout trace file."""
    layout = layout or jq_garment()
    rec = read_rollout(npz_path)
    return _write(rec.frames, rec.time, rec.events, Path(npz_path).stem, rec.label, out_dir,
                  layout, video, every_s, fps)
