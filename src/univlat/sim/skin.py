"""Simulated whole-body skin: taxel geometry on the G1, native tactile sensing, an ADC model.

Geometry. Every region of the skin layout is a grid of taxels 3 mm outside a collision surface
(a foam layer): the six torso patches on a garment box that replaces the torso capsule, and
each sleeve as 16 axial rows (8 on the upper arm, 8 on the forearm) by 16 around the arm.
Grid conventions, matching the layout's row-major channel lists:

- torso patches: rows run top to bottom, columns along the robot's +y (its right to its left);
  the shoulder strips lie on the garment's top face, columns running back to front;
- sleeves: row 0 at the shoulder, row 15 at the wrist; column 0 faces the body-frame +x of the
  upper arm (forward in the nominal pose), columns advance right-handed about the arm axis.

Sensing. Each region is a mesh whose vertices are the taxels, read by MuJoCo's native `tactile`
sensor: the penetration depth of the touching primitive at every vertex, i.e. the contact
footprint. The normal contact force on each skin-carrying body is shared over its footprint in
proportion to depth, so a taxel reads the force pressing on it.

ADC. force -> counts with a per-channel gain spread, a 3x3 spatial crosstalk between grid
neighbours, a per-channel baseline offset (fresh each episode, as a garment re-donned), Gaussian
noise, saturation at the layout's ADC maximum, and uint8 output per device, every raw channel
(unwired ones read only baseline and noise), as the real garment's driver does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from univlat.tactile.layout import Region, SkinLayout

FOAM = 0.003  # m: taxels sit this far outside the collider surface
GARMENT_CENTRE = np.array([0.008, 0.0, 0.16])  # torso_link frame
GARMENT_HALF = np.array([0.075, 0.105, 0.13])
ARM_RADIUS = 0.035
# (body, start, end) of the sleeve axis on each arm segment, shoulder to wrist
UPPER_ARM = ((0.0, 0.0, 0.03), (0.0, 0.0, -0.075))
FOREARM = ((0.0, 0.0, -0.01), (0.095, 0.0, -0.01))
FOREARM_CAPSULE = (-0.01, 0.0, -0.01, 0.10, 0.0, -0.01)  # extended to the wrist


class SkinGeometryError(ValueError):
    """The layout names a region the simulated garment has no place for."""


@dataclass(frozen=True)
class TaxelMesh:
    """One sensed mesh: `points[i]` (body frame) is the taxel of region cell `cells[i]`."""

    name: str
    body: str
    region: str
    points: np.ndarray  # (N, 3)
    cells: np.ndarray  # (N,) row-major cell index in the region grid
    faces: np.ndarray  # (M, 3) over points + ghost vertices
    ghost: np.ndarray  # (G, 3) extra vertices that make a single-row strip a valid mesh


def _torso_face_grid(rows: int, cols: int, face: str, u: tuple[float, float],
                     v: tuple[float, float]) -> np.ndarray:
    """(rows*cols, 3) points on a garment face; u spans columns, v spans rows."""
    c, h = GARMENT_CENTRE, GARMENT_HALF
    us = np.linspace(*u, cols)
    vs = np.linspace(*v, rows)
    pts = np.zeros((rows, cols, 3))
    for r in range(rows):
        for k in range(cols):
            if face == "front":
                pts[r, k] = (c[0] + h[0] + FOAM, us[k], vs[r])
            elif face == "back":
                pts[r, k] = (c[0] - h[0] - FOAM, us[k], vs[r])
            else:  # top
                pts[r, k] = (us[k], vs[r], c[2] + h[2] + FOAM)
    return pts.reshape(-1, 3)


# region name -> (face, column span, row span); rows listed top first
_TORSO_PLACEMENT = {
    "chest": ("front", (-0.085, 0.085), (0.26, 0.07)),
    "central_back": ("back", (-0.07, 0.07), (0.20, 0.05)),
    "left_upper_back": ("back", (0.035, 0.095), (0.27, 0.235)),
    "right_upper_back": ("back", (-0.095, -0.035), (0.27, 0.235)),
    "left_shoulder": ("top", (-0.05, 0.06), (0.07, 0.07)),
    "right_shoulder": ("top", (-0.05, 0.06), (-0.07, -0.07)),
}


def _ring_points(p0, p1, rows: int, cols: int, ref: np.ndarray) -> np.ndarray:
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    axis = (p1 - p0) / np.linalg.norm(p1 - p0)
    e1 = ref - axis * (ref @ axis)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    pts = []
    for r in range(rows):
        centre = p0 + (p1 - p0) * (r + 0.5) / rows
        for k in range(cols):
            th = 2 * math.pi * k / cols
            pts.append(centre + (ARM_RADIUS + FOAM) * (math.cos(th) * e1 + math.sin(th) * e2))
    return np.array(pts)


def _grid_faces(rows: int, cols: int, wrap: bool) -> list[list[int]]:
    faces = []
    for r in range(rows - 1):
        for k in range(cols if wrap else cols - 1):
            a, b = r * cols + k, r * cols + (k + 1) % cols
            faces += [[a, b, b + cols], [a, b + cols, a + cols]]
    return faces


def _mesh(name: str, body: str, region: str, points: np.ndarray, cells: np.ndarray,
          rows: int, cols: int, wrap: bool, inward: np.ndarray) -> TaxelMesh:
    faces = _grid_faces(rows, cols, wrap)
    ghost = np.zeros((0, 3))
    if not faces:  # a one-row strip: one ghost triangle 2 cm inside the body keeps it a mesh
        n = len(points)
        ghost = points[:1] + 0.02 * inward + np.array([[0, 0, 0], [0.004, 0, 0], [0, 0.004, 0]])
        faces = [[n, n + 1, n + 2]]
    return TaxelMesh(name, body, region, points, cells, np.asarray(faces, np.int32), ghost)


def skin_meshes(layout: SkinLayout) -> list[TaxelMesh]:
    """The sensed meshes for every region of `layout` (sleeves split over two arm links)."""
    meshes = []
    for region in layout.regions:
        rows, cols = region.grid
        if region.kind == "patch":
            if region.name not in _TORSO_PLACEMENT:
                raise SkinGeometryError(
                    f"layout {layout.name!r}: region {region.name!r} has no place on the "
                    f"simulated garment; known patches: {sorted(_TORSO_PLACEMENT)}")
            face, u, v = _TORSO_PLACEMENT[region.name]
            pts = _torso_face_grid(rows, cols, face, u, v)
            inward = {"front": np.array([-1.0, 0, 0]), "back": np.array([1.0, 0, 0]),
                      "top": np.array([0, 0, -1.0])}[face]
            meshes.append(_mesh(f"skin_{region.name}", "torso_link", region.name, pts,
                                np.arange(rows * cols), rows, cols, False, inward))
            continue
        side = region.name.split("_")[0]
        if side not in ("left", "right") or rows % 2:
            raise SkinGeometryError(
                f"layout {layout.name!r}: sleeve {region.name!r} must be named left_*/right_* "
                f"and have an even number of axial rows; got grid {region.grid}")
        half = rows // 2
        for part, body, (p0, p1), ref in (
                ("upper", f"{side}_shoulder_yaw_link", UPPER_ARM, np.array([1.0, 0, 0])),
                ("fore", f"{side}_elbow_link", FOREARM, np.array([0, 0, -1.0]))):
            pts = _ring_points(p0, p1, half, cols, ref)
            first = 0 if part == "upper" else half * cols
            meshes.append(_mesh(f"skin_{region.name}_{part}", body, region.name, pts,
                                first + np.arange(half * cols), half, cols, True,
                                np.zeros(3)))
    return meshes


def add_skin(spec: mujoco.MjSpec, layout: SkinLayout) -> list[TaxelMesh]:
    """Garment box + widened forearm capsules + one tactile sensor per taxel mesh."""
    torso = spec.body("torso_link")
    spec.delete(spec.geom("torso_collision"))
    torso.add_geom(name="garment_collision", type=mujoco.mjtGeom.mjGEOM_BOX,
                   pos=GARMENT_CENTRE, size=GARMENT_HALF, group=3, rgba=[0.2, 0.6, 0.2, 0.3],
                   solref=[0.01, 1.0])
    for side in ("left", "right"):
        spec.geom(f"{side}_elbow_yaw_collision").fromto = list(FOREARM_CAPSULE)
        for g in (f"{side}_elbow_yaw_collision", f"{side}_shoulder_yaw_collision"):
            spec.geom(g).solref = [0.01, 1.0]
    meshes = skin_meshes(layout)
    for m in meshes:
        verts = np.concatenate([m.points, m.ghost]).astype(np.float32)
        spec.add_mesh(name=m.name, uservert=verts.ravel().tolist(),
                      userface=m.faces.ravel().tolist(),
                      inertia=mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL)
        spec.body(m.body).add_geom(name=m.name, type=mujoco.mjtGeom.mjGEOM_MESH,
                                   meshname=m.name, contype=0, conaffinity=0, density=0,
                                   group=4, rgba=[1, 0.5, 0, 0.5])
        spec.add_sensor(name=m.name, type=mujoco.mjtSensor.mjSENS_TACTILE,
                        objtype=mujoco.mjtObj.mjOBJ_MESH, objname=m.name,
                        reftype=mujoco.mjtObj.mjOBJ_GEOM, refname=m.name)
    return meshes


@dataclass(frozen=True)
class ADCModel:
    counts_per_newton: float = 40.0
    gain_spread: float = 0.1  # per-channel gain ~ U(1 - s, 1 + s), fixed per garment
    crosstalk: float = 0.06  # share of a taxel's signal seen by each 4-neighbour
    baseline_max: float = 12.0  # per-channel offset ~ U(0, max) counts, fresh each episode
    noise_std: float = 1.0  # counts
    depth_eps: float = 1e-4  # m: footprint threshold


def _neighbour_matrix(region: Region) -> np.ndarray:
    """(cells, cells) 4-neighbour adjacency; sleeves wrap around the circumference."""
    rows, cols = region.grid
    n = rows * cols
    adj = np.zeros((n, n), np.float32)
    for r in range(rows):
        for k in range(cols):
            i = r * cols + k
            for dr, dk in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                rr, kk = r + dr, k + dk
                if region.kind == "sleeve":
                    kk %= cols
                if 0 <= rr < rows and 0 <= kk < cols:
                    adj[i, rr * cols + kk] = 1.0
    return adj


@dataclass
class SkinSensor:
    """Reads raw per-device uint8 frames from a compiled model with the skin added."""

    model: mujoco.MjModel
    layout: SkinLayout
    meshes: list[TaxelMesh]
    adc: ADCModel = field(default_factory=ADCModel)
    seed: int = 0

    def __post_init__(self) -> None:
        m = self.model
        sensor_index, taxel_region, taxel_cell, taxel_body = [], [], [], []
        for mesh in self.meshes:
            sid = m.sensor(mesh.name).id
            mid = m.mesh(mesh.name).id
            gid = m.geom(mesh.name).id
            nvert = m.mesh_vertnum[mid]
            expect = len(mesh.points) + len(mesh.ghost)
            if nvert != expect or m.sensor_dim[sid] < nvert:
                raise RuntimeError(f"{mesh.name}: compiled mesh has {nvert} vertices, "
                                   f"expected {expect}")
            # compiled meshes are re-centred and rotated: match vertices back by position
            v = m.mesh_vert[m.mesh_vertadr[mid] : m.mesh_vertadr[mid] + nvert].astype(float)
            rot = np.zeros(9)
            mujoco.mju_quat2Mat(rot, m.geom_quat[gid])
            v_body = v @ rot.reshape(3, 3).T + m.geom_pos[gid]
            dist = np.linalg.norm(v_body[None] - mesh.points[:, None], axis=2)  # (N, nvert)
            order = dist.argmin(1)
            if len(set(order.tolist())) != len(order) or dist.min(1).max() > 1e-4:
                raise RuntimeError(f"{mesh.name}: taxels could not be matched to vertices")
            sensor_index.append(m.sensor_adr[sid] + order)  # depth block comes first
            taxel_region.append(np.full(len(order), self.layout.region_names.index(mesh.region)))
            taxel_cell.append(mesh.cells)
            taxel_body.append(np.full(len(order), m.body(mesh.body).id))
        self._sensor_index = np.concatenate(sensor_index)
        region_of = np.concatenate(taxel_region)
        cell_of = np.concatenate(taxel_cell)
        body_of = np.concatenate(taxel_body)
        self.bodies = np.unique(body_of)
        body_slot = {int(b): i for i, b in enumerate(self.bodies)}
        self._taxel_slot = np.array([body_slot[int(b)] for b in body_of])
        self._slot_of_body = np.full(m.nbody, -1, np.int64)  # body id -> slot, -1 if no skin
        self._slot_of_body[self.bodies] = np.arange(len(self.bodies))
        self._slot_of_body = self._slot_of_body.tolist()  # plain lists: fast scalar lookups
        self._body_of_geom = np.asarray(m.geom_bodyid, np.int64).tolist()
        # taxel order -> (device, raw channel); crosstalk in region-cell space
        self.num_taxels = len(region_of)
        self._channel_of = np.zeros(self.num_taxels, np.int64)
        self._crosstalk = np.eye(self.num_taxels, dtype=np.float32)
        for ri, region in enumerate(self.layout.regions):
            idx = np.flatnonzero(region_of == ri)
            cells = cell_of[idx]
            if sorted(cells.tolist()) != list(range(len(region.channels))):
                raise RuntimeError(f"region {region.name!r}: taxels do not cover its grid")
            self._channel_of[idx] = np.asarray(region.channels)[cells]
            adj = _neighbour_matrix(region)[np.ix_(cells, cells)]
            self._crosstalk[np.ix_(idx, idx)] += self.adc.crosstalk * adj
        self._region_taxels = {r.name: np.flatnonzero(region_of == ri)
                               for ri, r in enumerate(self.layout.regions)}
        self._device_idx = {d.name: np.flatnonzero(
            [self.layout.regions[r].device == d.name for r in region_of])
            for d in self.layout.devices}
        rng = np.random.default_rng(self.seed)
        self.gain = rng.uniform(1 - self.adc.gain_spread, 1 + self.adc.gain_spread,
                                self.num_taxels)
        # every device's channels side by side in one buffer: one noise draw, one clip per read
        self._device_span, start = {}, 0
        for dev in self.layout.devices:
            self._device_span[dev.name] = (start, start + dev.channels)
            start += dev.channels
        self._total_channels = start
        self._flat_channel = np.zeros(self.num_taxels, np.int64)
        for dev in self.layout.devices:
            idx = self._device_idx[dev.name]
            self._flat_channel[idx] = self._device_span[dev.name][0] + self._channel_of[idx]
        self._crosstalk_rows = np.ascontiguousarray(self._crosstalk.T)  # row i: taxel i's spread
        self._rng = rng
        self._noise_left = 0
        self._force6 = np.zeros(6)
        self._set_baseline({d.name: np.zeros(d.channels) for d in self.layout.devices})

    def _set_baseline(self, baseline: dict[str, np.ndarray]) -> None:
        self.baseline = baseline
        self._baseline_flat = np.concatenate([baseline[d.name] for d in self.layout.devices])

    def new_episode(self, rng: np.random.Generator) -> None:
        """Fresh per-channel baseline offsets and noise stream."""
        self._rng = rng
        self._noise_left = 0
        self._set_baseline({d.name: rng.uniform(0, self.adc.baseline_max, d.channels)
                            for d in self.layout.devices})

    def body_forces(self, data: mujoco.MjData) -> np.ndarray:
        """(bodies,) total normal contact force on each skin-carrying body, N."""
        out = np.zeros(len(self.bodies))
        slot_of, geom_body = self._slot_of_body, self._body_of_geom
        for i in range(data.ncon):
            c = data.contact[i]
            slot = max(slot_of[geom_body[c.geom1]], slot_of[geom_body[c.geom2]])
            if slot < 0:
                continue
            mujoco.mj_contactForce(self.model, data, i, self._force6)
            out[slot] += abs(self._force6[0])
        return out

    def taxel_forces(self, data: mujoco.MjData) -> np.ndarray:
        """(taxels,) newtons pressing on each taxel, before the ADC."""
        forces = self.body_forces(data)
        if not forces.any():  # nothing touches the skin: skip the depth maps
            return np.zeros(self.num_taxels)
        depth = data.sensordata[self._sensor_index]
        w = np.where(depth > self.adc.depth_eps, depth, 0.0)
        wsum = np.bincount(self._taxel_slot, weights=w, minlength=len(self.bodies))
        share = np.divide(forces, wsum, out=np.zeros_like(forces), where=wsum > 0)
        return w * share[self._taxel_slot]

    def region_force(self, data: mujoco.MjData, region: str) -> float:
        """Newtons the taxels of one region bear now (before the ADC): a touch the region's
        skin can show, where a body's contact force also counts contacts between its patches
        (an expert that decides on touch reads this, not the body's force)."""
        if region not in self._region_taxels:
            raise KeyError(f"skin region {region!r}: not in layout {self.layout.name!r} "
                           f"(regions: {sorted(self._region_taxels)})")
        return float(self.taxel_forces(data)[self._region_taxels[region]].sum())

    def read(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """{device: (channels,) uint8} raw counts, as the garment's driver delivers them."""
        if self._noise_left == 0:  # noise drawn in blocks: one generator call per second
            self._noise = self._rng.standard_normal((100, self._total_channels))
            self._noise *= self.adc.noise_std
            self._noise_left = len(self._noise)
        self._noise_left -= 1
        raw = self._noise[self._noise_left] + self._baseline_flat
        force = self.taxel_forces(data)
        hot = np.flatnonzero(force)  # usually a handful: crosstalk only from those taxels
        if hot.size:
            signal = (force[hot] * self.gain[hot]) @ self._crosstalk_rows[hot]
            raw[self._flat_channel] += signal * self.adc.counts_per_newton
        np.rint(raw, out=raw)
        np.clip(raw, 0, float(self.layout.adc_max), out=raw)
        frames = raw.astype(np.uint8)
        return {name: frames[a:b] for name, (a, b) in self._device_span.items()}

    def patch_channels(self, region: str) -> tuple[str, np.ndarray]:
        """(device, raw channels) of one region: where a test or an expert looks."""
        r = self.layout.regions[self.layout.region_names.index(region)]
        return r.device, np.asarray(r.channels)
