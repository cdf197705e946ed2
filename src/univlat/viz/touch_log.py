"""Log an episode of the G1 with skin to rerun, recorded or live, on two timelines:
`frame_index` (control steps) and `timestamp` (seconds), as LeRobot's own viewer does.

Entities:
    cameras/<view>            the robot's cameras (JPEG-compressed)
    state, action             the proprioception and the motion tokens, one series per dim
    skin/grid/<region>        each patch's and sleeve's taxel grid as a colour-mapped image
    skin/body/map             the 2-D front/back body map (cells filled by touch)
    skin/body/contacts        its touched cells as points on it (size by count)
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

from univlat.eval.bodymap import VMAX
from univlat.tactile.layout import SkinLayout
from univlat.viz import require_rerun
from univlat.viz.skin_view import (
    TOUCHED,
    BodyMapImage,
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
EYE_POSITION, EYE_TARGET = (-0.75, -0.6, 1.25), (0.0, 0.0, 0.95)  # the 3-D view's first eye (m)


class TouchLog:
    """One rerun recording of one robot with skin. `open` picks the sink: a `.rrd` file, a
    running viewer (`connect`), or a viewer spawned here."""

    def __init__(self, rec: Any, layout: SkinLayout, views: Sequence[str] = (),
                 state_names: Sequence[str] | None = None, body: BodyPoints | None = None,
                 vmax: float = VMAX) -> None:
        self.rr = require_rerun()
        self.rec, self.layout, self.views, self.vmax = rec, layout, tuple(views), vmax
        self.schematic = Schematic.of(layout)
        self.body_map = BodyMapImage(self.schematic)
        self.body = body
        self._static(state_names)

    @classmethod
    def open(cls, layout: SkinLayout, views: Sequence[str] = (), name: str = "episode",
             save: str | Path | None = None, connect: str | None = None, spawn: bool = False,
             **kwargs: Any) -> TouchLog:
        rr = require_rerun()
        rec = rr.RecordingStream(APP_ID)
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
        body = rrb.Spatial2DView(origin="skin/body", name="body map: front | back")
        left = rrb.Vertical(*cams, body, row_shares=[1] * len(cams) + [2])
        right = rrb.Vertical(
            rrb.Spatial3DView(origin="skin/robot", name="skin on the robot",
                              eye_controls=rrb.EyeControls3D(  # behind and beside the G1
                                  position=EYE_POSITION, look_target=EYE_TARGET,
                                  eye_up=(0.0, 0.0, 1.0), tracking_entity="skin/robot/taxels")),
            rrb.TimeSeriesView(origin="skin/mean", name="region means (counts)"),
            rrb.Tabs(rrb.TimeSeriesView(origin="state", name="state"),
                     rrb.TimeSeriesView(origin="action", name="action")),
            rrb.TextLogView(origin="events", name="events"))
        return rrb.Blueprint(rrb.Horizontal(left, rrb.Grid(*grids), right,
                                            column_shares=[2, 2, 3]),
                             rrb.TimePanel(timeline="frame_index"))

    def _static(self, state_names: Sequence[str] | None) -> None:
        rr, rec = self.rr, self.rec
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
        rec.log("skin/body/map", rr.Image(self.body_map.render(values, self.vmax)))
        on = values >= TOUCHED
        rec.log("skin/body/contacts", rr.Points2D(
            self.body_map.to_pixels(s.centres[on]),
            radii=self.body_map.px * (0.25 + 0.35 * np.clip(values[on] / self.vmax, 0, 1)),
            colors=[200, 0, 40], draw_order=2.0))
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
