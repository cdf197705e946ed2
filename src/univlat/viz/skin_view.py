"""The skin as pictures a person reads at a glance: each patch and sleeve's taxel grid as a
colour-mapped image, and the same values on the body (the 2-D front/back schematic of
`univlat.eval.bodymap`, and 3-D taxel positions on the simulated G1).

One fixed colour scale (0..`VMAX` corrected counts, the body map figures' own) for every
frame, so colours compare across time and episodes. Pure numpy: no viewer here.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from univlat.eval.bodymap import CMAP, OUTLINE_BOXES, OUTLINE_HEADS, VMAX, cell_rects
from univlat.tactile.layout import SkinLayout
from univlat.tactile.preprocess import TactilePreprocessor, estimate_baseline, pool_sleeve

IMAGE_CELL_PX = 8  # a taxel's side in a grid image
MAP_PX = 12  # pixels per schematic cell unit in the body map image
LUT_SIZE = 256
TOUCHED = 5.0  # corrected counts: a taxel at or above this is drawn as a contact point


@lru_cache(maxsize=4)
def _lut(cmap: str) -> np.ndarray:
    from matplotlib import colormaps

    return (colormaps[cmap](np.linspace(0.0, 1.0, LUT_SIZE))[:, :3] * 255).round().astype(
        np.uint8)


def colour_map(values: np.ndarray, vmax: float = VMAX, cmap: str = CMAP) -> np.ndarray:
    """(...,) corrected counts -> (..., 3) uint8 RGB on the fixed scale 0..`vmax`."""
    scaled = np.clip(np.asarray(values, np.float64) / vmax, 0.0, 1.0)
    return _lut(cmap)[np.rint(scaled * (LUT_SIZE - 1)).astype(np.intp)]


def grid_image(grid: np.ndarray, vmax: float = VMAX, cell_px: int = IMAGE_CELL_PX) -> np.ndarray:
    """(rows, cols) corrected counts -> (rows * cell_px, cols * cell_px, 3) uint8, one square
    of colour per taxel (no smoothing between taxels)."""
    rgb = colour_map(grid, vmax)
    return np.repeat(np.repeat(rgb, cell_px, axis=0), cell_px, axis=1)


class SkinGrids:
    """Raw device frames -> corrected taxel grids per region, in layout order: baseline
    (given, or the mean of the first `baseline_frames` frames seen), then the deadband."""

    def __init__(self, layout: SkinLayout, deadband: float = 2.0, baseline_frames: int = 10,
                 baseline: dict[str, np.ndarray] | None = None) -> None:
        self.layout, self.baseline_frames = layout, baseline_frames
        self.pre = TactilePreprocessor(layout, deadband)
        self.baseline = baseline
        self._first: list[dict[str, np.ndarray]] = []

    def episode(self, frames: dict[str, np.ndarray]) -> list[np.ndarray]:
        """A whole episode {device: (T, C)} -> [(T, rows, cols)] per region; the baseline, when
        not given, from its first frames."""
        frames = {d: np.asarray(f) for d, f in frames.items()}
        base = self.baseline or {d: estimate_baseline(frames[d], self.baseline_frames)
                                 for d in self.layout.device_names}
        return [np.asarray(g, np.float32) for g in self.pre.region_grids(frames, base)]

    def step(self, frame: dict[str, np.ndarray]) -> list[np.ndarray]:
        """One live frame {device: (C,)} -> [(rows, cols)] per region. Until the baseline's
        frames are in, the running mean of those seen so far is the baseline."""
        frame = {d: np.asarray(frame[d]) for d in self.layout.device_names}
        base = self.baseline
        if base is None:
            self._first.append(frame)
            base = {d: np.mean([f[d] for f in self._first], axis=0, dtype=np.float32)
                    for d in frame}
            if len(self._first) >= self.baseline_frames:
                self.baseline = base
        return [np.asarray(g, np.float32) for g in self.pre.region_grids(frame, base)]


def schematic_values(grids: list[np.ndarray], layout: SkinLayout) -> list[np.ndarray]:
    """Per region, the values the 2-D schematic draws: a patch's grid, a sleeve's axial
    profile (the mean around the arm), flat in the schematic's cell order."""
    return [np.asarray(pool_sleeve(g) if r.kind == "sleeve" else g, np.float32).ravel()
            for r, g in zip(layout.regions, grids, strict=True)]


@dataclass(frozen=True)
class Schematic:
    """The front/back schematic's cells, all regions concatenated: (N, 2) mins and sizes,
    and for each cell the region and the index into that region's schematic values."""

    mins: np.ndarray
    sizes: np.ndarray
    region: np.ndarray
    index: np.ndarray

    @classmethod
    def of(cls, layout: SkinLayout) -> Schematic:
        rects = cell_rects(layout)
        mins, sizes, region, index = [], [], [], []
        for k, r in enumerate(layout.regions):
            for cells in rects[r.name]:  # a sleeve is drawn in both views
                mins.append(cells[:, :2])
                sizes.append(cells[:, 2:])
                region.append(np.full(len(cells), k))
                index.append(np.arange(len(cells)))
        return cls(np.concatenate(mins), np.concatenate(sizes), np.concatenate(region),
                   np.concatenate(index))

    def values(self, per_region: list[np.ndarray]) -> np.ndarray:
        """(N,) the value of each cell, from `schematic_values`."""
        return _gather(per_region, self.region, self.index)

    @property
    def centres(self) -> np.ndarray:
        return self.mins + self.sizes / 2


class BodyMapImage:
    """The schematic rasterised: filled cells (a viewer's 2-D boxes are outlines only) over
    the grey torso, head and leg outline, `MAP_PX` pixels per cell unit, y down."""

    BACKGROUND, BODY = (255, 255, 255), (228, 228, 228)

    def __init__(self, schematic: Schematic, px: int = MAP_PX, margin: float = 0.6) -> None:
        self.schematic, self.px = schematic, px
        boxes = np.asarray(OUTLINE_BOXES, np.float64)
        lo = np.minimum(schematic.mins.min(0), boxes[:, :2].min(0)) - margin
        hi = np.maximum((schematic.mins + schematic.sizes).max(0),
                        (boxes[:, :2] + boxes[:, 2:]).max(0))
        hi = np.maximum(hi, np.asarray(OUTLINE_HEADS).max(0) + 1.4) + margin
        self.lo, self.hi = lo, hi
        w, h = np.ceil((hi - lo) * px).astype(int)
        self.background = np.empty((h, w, 3), np.uint8)
        self.background[:] = self.BACKGROUND
        for x, y, bw, bh in boxes:
            self._fill(self.background, x, y, bw, bh, self.BODY, inset=0)
        yy, xx = np.mgrid[0:h, 0:w]
        for cx, cy in OUTLINE_HEADS:
            px_c = self.to_pixels(np.array([[cx, cy]]))[0]
            self.background[(xx - px_c[0]) ** 2 + (yy - px_c[1]) ** 2 <= (1.4 * px) ** 2] = \
                self.BODY
        self.cell_of_pixel = np.full((h, w), -1, np.intp)
        for k, ((x, y), (bw, bh)) in enumerate(zip(schematic.mins, schematic.sizes,
                                                    strict=True)):
            self._fill(self.cell_of_pixel, x, y, bw, bh, k, inset=1)

    def _rows_cols(self, x: float, y: float, w: float, h: float, inset: int):
        (c0, r0), (c1, r1) = self.to_pixels(np.array([[x, y + h], [x + w, y]])).round(
            ).astype(int)
        return slice(r0 + inset, max(r0 + inset, r1 - inset)), \
            slice(c0 + inset, max(c0 + inset, c1 - inset))

    def _fill(self, target: np.ndarray, x, y, w, h, value, inset: int) -> None:
        rows, cols = self._rows_cols(x, y, w, h, inset)
        target[rows, cols] = value

    def to_pixels(self, xy: np.ndarray) -> np.ndarray:
        """Schematic (x, y up) -> image (column, row) pixel coordinates."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        return np.stack([(xy[:, 0] - self.lo[0]) * self.px,
                         (self.hi[1] - xy[:, 1]) * self.px], axis=1)

    def render(self, values: np.ndarray, vmax: float = VMAX) -> np.ndarray:
        """(N,) cell values (`Schematic.values`) -> (H, W, 3) uint8 body map."""
        img = self.background.copy()
        on = self.cell_of_pixel >= 0
        img[on] = colour_map(np.asarray(values)[self.cell_of_pixel[on]], vmax)
        return img


@dataclass(frozen=True)
class BodyPoints:
    """Taxels on the robot in 3-D (metres, world frame): `points[k]` is the taxel of cell
    `cells[k]` of region `regions[k]`; `bones` (B, 2, 3) a stick figure of the robot's links."""

    points: np.ndarray
    regions: np.ndarray
    cells: np.ndarray
    bones: np.ndarray

    def values(self, grids: list[np.ndarray]) -> np.ndarray:
        """(N,) each taxel's corrected count, from full region grids."""
        return _gather(grids, self.regions, self.cells)


def _gather(per_region: list[np.ndarray], region: np.ndarray, index: np.ndarray) -> np.ndarray:
    """values[k] = per_region[region[k]].flat[index[k]], in one indexing."""
    flat = [np.asarray(v, np.float32).ravel() for v in per_region]
    offsets = np.cumsum([0] + [len(v) for v in flat[:-1]])
    return np.concatenate(flat)[offsets[region] + index]


def body_points(env) -> BodyPoints:
    """Where each taxel of a `G1SkinEnv` is now, and its links (pelvis and below it)."""
    m, d = env.model, env.data
    names = [r.name for r in env.layout.regions]
    points, regions, cells = [], [], []
    for mesh in env.skin.meshes:
        body = m.body(mesh.body).id
        rot = d.xmat[body].reshape(3, 3)
        points.append(mesh.points @ rot.T + d.xpos[body])
        regions.append(np.full(len(mesh.points), names.index(mesh.region)))
        cells.append(mesh.cells)
    root = m.body("pelvis").id
    robot = {root}
    for b in range(root + 1, m.nbody):  # bodies are numbered parents first
        if m.body_parentid[b] in robot:
            robot.add(b)
    bones = [(d.xpos[m.body_parentid[b]], d.xpos[b]) for b in sorted(robot - {root})]
    return BodyPoints(np.concatenate(points).astype(np.float32), np.concatenate(regions),
                      np.concatenate(cells), np.asarray(bones, np.float32))


def standing_body_points(layout: SkinLayout) -> BodyPoints | None:
    """The taxels on the simulated G1 standing (for a recorded episode, which has no body
    pose); None without the sim extra."""
    try:
        from univlat.sim.env import G1SkinEnv, SimSettings
        from univlat.sim.tasks import make_task
    except ImportError:
        return None
    env = G1SkinEnv(make_task("backtap"), SimSettings(layout=layout))
    try:
        env.reset(0)
        return body_points(env)
    finally:
        env.close()
