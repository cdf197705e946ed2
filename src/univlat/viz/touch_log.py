"""Log an episode of the G1 with skin to rerun, recorded or live, on two timelines:
`frame_index` (control steps) and `timestamp` (seconds), as LeRobot's own viewer does.

Entities:
    cameras/<view>            the robot's cameras (JPEG-compressed)
    state, action             the proprioception and the motion tokens, one series per dim
    skin/grid/<region>        each patch's and sleeve's taxel grid as a colour-mapped image
    skin/body/cells           the 2-D front/back body map (boxes coloured by touch)
    skin/body/contacts        its touched cells as points (size by count)
    skin/robot/{taxels,links} the taxels on the robot in 3-D, and its links
    skin/mean                 each region's mean corrected count over time
    events/<kind>             task events, chunk boundaries, swaps, held tokens, validity
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from univlat.eval.bodymap import OUTLINE_BOXES, OUTLINE_HEADS, VMAX
from univlat.tactile.layout import SkinLayout
from univlat.viz import require_rerun
from univlat.viz.skin_view import (
    TOUCHED,
    BodyPoints,
    Schematic,
    colour_map,
    grid_image,
    schematic_values,
)

log = logging.getLogger(__name__)

APP_ID = "univlat"
EVENT_LEVELS = {"task": "INFO", "chunk": "DEBUG", "swap": "INFO", "held": "WARN",
                "rejected": "WARN", "blocked": "ERROR", "failed": "ERROR"}
JPEG_QUALITY = 90
FLUSH_TIMEOUT_S = 10.0


class TouchLog:
    """One rerun recording of one robot with skin. `open` picks the sink: a `.rrd` file, a
    running viewer (`connect`), or a viewer spawned here."""

    def __init__(self, rec: Any, layout: SkinLayout, views: Sequence[str] = (),
                 state_names: Sequence[str] | None = None, body: BodyPoints | None = None,
                 vmax: float = VMAX) -> None:
        self.rr = require_rerun()
        self.rec, self.layout, self.views, self.vmax = rec, layout, tuple(views), vmax
        self.schematic = Schematic.of(layout)
        self.body = body
        self._static(state_names)

    @classmethod
    def open(cls, layout: SkinLayout, views: Sequence[str] = (), name: str = "episode",
             save: str | Path | None = None, connect: str | None = None, spawn: bool = False,
             **kwargs: Any) -> TouchLog:
        rr = require_rerun()
        rec = rr.RecordingStream(APP_ID, recording_id=None)
        rec.send_recording_name(name)
        log_ = cls(rec, layout, views, **kwargs)
        blueprint = log_.blueprint()
        if save is not None:
            Path(save).parent.mkdir(parents=True, exist_ok=True)
            rec.save(str(save), default_blueprint=blueprint)
        elif connect is not None:
            rec.connect_grpc(connect, default_blueprint=blueprint)
        elif spawn:
            rec.spawn(default_blueprint=blueprint)
        else:
            raise ValueError("rerun log: give save=FILE.rrd, connect=URL or spawn=True")
        return log_

    # ------------------------------------------------------------------ layout
    def blueprint(self) -> Any:
        """Cameras and the body map on the left, the grids in the middle, the 3-D body and
        the time series on the right, events under them."""
        import rerun.blueprint as rrb

        cams = [rrb.Spatial2DView(origin=f"cameras/{v}", name=v) for v in self.views]
        grids = [rrb.Spatial2DView(origin=f"skin/grid/{r.name}", name=r.name.replace("_", " "))
                 for r in self.layout.regions]
        left = rrb.Vertical(*cams, rrb.Spatial2DView(origin="skin/body", name="body map"),
                            row_shares=[1] * len(cams) + [2])
        right = rrb.Vertical(
            rrb.Spatial3DView(origin="skin/robot", name="skin on the robot"),
            rrb.TimeSeriesView(origin="skin/mean", name="region means (counts)"),
            rrb.Tabs(rrb.TimeSeriesView(origin="state", name="state"),
                     rrb.TimeSeriesView(origin="action", name="action")),
            rrb.TextLogView(origin="events", name="events"))
        return rrb.Blueprint(rrb.Horizontal(left, rrb.Grid(*grids), right,
                                            column_shares=[2, 2, 3]),
                             rrb.TimePanel(timeline="frame_index"))

    def _static(self, state_names: Sequence[str] | None) -> None:
        rr, rec = self.rr, self.rec
        boxes = np.asarray(OUTLINE_BOXES, np.float32)
        rec.log("skin/body/outline", rr.Boxes2D(mins=_top_left(boxes[:, :2], boxes[:, 2:]),
                                               sizes=boxes[:, 2:], colors=[225, 225, 225],
                                               draw_order=0.0), static=True)
        rec.log("skin/body/heads", rr.Points2D(_flip(np.asarray(OUTLINE_HEADS)), radii=1.4,
                                               colors=[225, 225, 225], draw_order=0.5),
                static=True)
        if state_names:
            rec.log("state", rr.SeriesLines(names=list(state_names)), static=True)
        rec.log("skin/mean", rr.SeriesLines(names=list(self.layout.region_names)), static=True)
        if self.body is not None:
            self._log_links(self.body, static=True)

    def _log_links(self, body: BodyPoints, static: bool = False) -> None:
        self.rec.log("skin/robot/links", self.rr.LineStrips3D(body.bones, colors=[150, 150, 160],
                                                               radii=0.006), static=static)

    # ------------------------------------------------------------------ per step
    def set_time(self, frame_index: int, timestamp: float) -> None:
        self.rec.set_time("frame_index", sequence=int(frame_index))
        self.rec.set_time("timestamp", duration=float(timestamp))

    def cameras(self, images: dict[str, np.ndarray]) -> None:
        for view, img in images.items():
            self.rec.log(f"cameras/{view}",
                         self.rr.Image(np.asarray(img)).compress(jpeg_quality=JPEG_QUALITY))

    def vectors(self, state: np.ndarray | None = None, action: np.ndarray | None = None) -> None:
        if state is not None:
            self.rec.log("state", self.rr.Scalars(np.asarray(state, np.float64).ravel()))
        if action is not None:
            self.rec.log("action", self.rr.Scalars(np.asarray(action, np.float64).ravel()))

    def skin(self, grids: list[np.ndarray], body: BodyPoints | None = None) -> None:
        """One frame of corrected grids (layout order): images, body map, 3-D taxels, means.
        `body`: where the taxels are now (a live sim), else the standing pose given at open."""
        rr, rec = self.rr, self.rec
        for r, g in zip(self.layout.regions, grids, strict=True):
            rec.log(f"skin/grid/{r.name}", rr.Image(grid_image(g, self.vmax)))
        rec.log("skin/mean", rr.Scalars([float(np.mean(g)) for g in grids]))
        s = self.schematic
        values = s.values(schematic_values(grids, self.layout))
        rec.log("skin/body/cells", rr.Boxes2D(mins=_top_left(s.mins, s.sizes),
                                              sizes=s.sizes, colors=colour_map(values,
                                                                               self.vmax),
                                              draw_order=1.0))
        on = values >= TOUCHED
        rec.log("skin/body/contacts", rr.Points2D(
            _flip(s.centres[on]), radii=0.25 + 0.5 * np.clip(values[on] / self.vmax, 0, 1),
            colors=colour_map(values[on], self.vmax), draw_order=2.0))
        body = body or self.body
        if body is not None:
            if body is not self.body:
                self._log_links(body)
            v = body.values(grids)
            rec.log("skin/robot/taxels", rr.Points3D(
                body.points, colors=colour_map(v, self.vmax),
                radii=np.where(v >= TOUCHED, 0.008, 0.004)))

    def event(self, kind: str, text: str) -> None:
        """An event at the current time: `kind` one of EVENT_LEVELS (its log level)."""
        self.rec.log(f"events/{kind}", self.rr.TextLog(text, level=EVENT_LEVELS.get(kind,
                                                                                   "INFO")))

    def close(self) -> None:
        self.rec.flush(timeout_sec=FLUSH_TIMEOUT_S)  # a viewer that went away must not hang us
        self.rec.disconnect()


def _top_left(mins: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """A y-up rectangle's lower-left corner -> its top-left in rerun's y-down 2-D space."""
    return _flip(np.asarray(mins, np.float32) + np.asarray(sizes, np.float32) * [0, 1])


def _flip(xy: np.ndarray) -> np.ndarray:
    """The schematic's y-up cell units to rerun's 2-D image convention (y down)."""
    xy = np.asarray(xy, np.float32).reshape(-1, 2)
    return xy * np.array([1.0, -1.0], np.float32)
