"""The simulated skin: a press lights its own region and nothing else; counts follow force."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from univlat.sim.decoder import MotionDecoder
from univlat.sim.robot import PHYSICS_DT, RobotHandles, build_robot_spec, nominal_pose
from univlat.sim.skin import ADCModel, SkinSensor, add_skin, skin_meshes
from univlat.tactile.layout import jq_garment

LAYOUT = jq_garment()
PROBE_R = 0.012


def _scene():
    spec = build_robot_spec()
    meshes = add_skin(spec, LAYOUT)
    probe = spec.worldbody.add_body(name="probe", pos=[1.5, 0, 1.0], gravcomp=1.0)
    probe.add_freejoint(name="probe")
    probe.add_geom(name="probe", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[PROBE_R], mass=0.2)
    model = spec.compile()
    data = mujoco.MjData(model)
    handles = RobotHandles.resolve(model)
    data.qpos[handles.qpos] = nominal_pose()
    decoder = MotionDecoder(model, handles, 0.02)
    decoder.reset_state(np.zeros(3))
    adc = ADCModel(noise_std=0.0, baseline_max=0.0, crosstalk=0.0)
    sensor = SkinSensor(model, LAYOUT, meshes, adc)
    mujoco.mj_forward(model, data)
    return model, data, decoder, sensor


def _taxel_point(region: str, row: int, col: int) -> tuple[str, np.ndarray, np.ndarray]:
    """(body, point, outward normal) of one taxel, body frame."""
    for mesh in skin_meshes(LAYOUT):
        r = LAYOUT.regions[LAYOUT.region_names.index(region)]
        cell = row * r.grid[1] + col
        hit = np.flatnonzero(mesh.cells == cell)
        if mesh.region == region and hit.size:
            p = mesh.points[hit[0]]
            if r.kind == "sleeve":
                # outward = away from the arm axis
                ax0 = np.array([0.0, 0, 0.03]) if "upper" in mesh.name else np.array([0, 0, -0.01])
                ax1 = np.array([0.0, 0, -0.075]) if "upper" in mesh.name else np.array(
                    [0.095, 0, -0.01])
                axis = (ax1 - ax0) / np.linalg.norm(ax1 - ax0)
                radial = (p - ax0) - axis * ((p - ax0) @ axis)
                return mesh.body, p, radial / np.linalg.norm(radial)
            face_normal = {"chest": [1, 0, 0], "central_back": [-1, 0, 0],
                           "left_upper_back": [-1, 0, 0], "right_upper_back": [-1, 0, 0],
                           "left_shoulder": [0, 0, 1], "right_shoulder": [0, 0, 1]}[region]
            return mesh.body, p, np.asarray(face_normal, float)
    raise AssertionError(region)


def _press(region: str, row: int, col: int, force: float, seconds: float = 0.4):
    return _press_scene(region, row, col, force, seconds)[0]


def _press_scene(region: str, row: int, col: int, force: float, seconds: float = 0.4):
    """(max raw frame over 5 reads, data, sensor) with the probe pressing one taxel."""
    model, data, decoder, sensor = _scene()
    body_name, point, normal = _taxel_point(region, row, col)
    body = model.body(body_name).id
    probe = model.body("probe").id
    qadr = model.jnt_qposadr[model.joint("probe").id]
    dadr = model.jnt_dofadr[model.joint("probe").id]
    rot = data.xmat[body].reshape(3, 3)
    data.qpos[qadr : qadr + 3] = data.xpos[body] + rot @ (point + normal * (PROBE_R + 0.01))
    mujoco.mj_forward(model, data)
    frames = []
    for _ in range(int(seconds / PHYSICS_DT)):
        rot = data.xmat[body].reshape(3, 3)
        n = rot @ normal
        target = data.xpos[body] + rot @ (point + normal * PROBE_R)
        p, v = data.xpos[probe], data.qvel[dadr : dadr + 3]
        f = 400 * (target - p) - 30 * v
        f = f - n * (f @ n) - n * force - n * 3 * (v @ n)
        data.xfrc_applied[probe, :3] = f
        decoder.apply(data, PHYSICS_DT)
        mujoco.mj_step(model, data)
    for _ in range(5):
        mujoco.mj_step(model, data)
        frames.append(sensor.read(data))
    return ({d: np.max([f[d] for f in frames], axis=0).astype(int) for d in frames[0]}, data,
            sensor)


def _region_max(frame: dict[str, np.ndarray]) -> dict[str, int]:
    return {r.name: int(frame[r.device][list(r.channels)].max()) for r in LAYOUT.regions}


@pytest.mark.parametrize("region,row,col", [
    ("chest", 2, 3), ("central_back", 2, 4), ("left_upper_back", 0, 2),
    ("right_upper_back", 1, 1), ("left_shoulder", 0, 1), ("right_shoulder", 0, 2),
    ("left_arm", 4, 4), ("left_arm", 12, 0), ("right_arm", 3, 8), ("right_arm", 11, 12)])
def test_press_lights_only_its_region(region, row, col):
    frame = _press(region, row, col, force=4.0)
    peaks = _region_max(frame)
    assert peaks[region] > 40, peaks
    others = {k: v for k, v in peaks.items() if k != region}
    assert max(others.values()) == 0, others
    # unwired channels stay silent too
    for dev in LAYOUT.devices:
        unwired = sorted(set(range(dev.channels)) - set(LAYOUT.valid_channels(dev.name)))
        if unwired:
            assert frame[dev.name][unwired].max() == 0
    # the pressed taxel is (one of) the strongest of its region: the channel map is right
    r = LAYOUT.regions[LAYOUT.region_names.index(region)]
    grid = frame[r.device][list(r.channels)].reshape(r.grid)
    if r.kind == "sleeve":  # the press lands on the pressed ring
        assert grid[row].max() >= 0.5 * grid.max()
    else:
        assert grid[row, col] >= 0.5 * grid.max()


def test_region_force_is_the_press_on_that_region_only():
    """What an expert that decides on touch reads: the probe's 4 N on the chest, 0 on every
    other region; an unknown region is a KeyError naming it."""
    _, data, sensor = _press_scene("chest", 2, 3, force=4.0)
    assert sensor.region_force(data, "chest") == pytest.approx(4.0, rel=0.25)
    for other in ("central_back", "left_shoulder", "left_arm", "right_arm"):
        assert sensor.region_force(data, other) == 0.0
    with pytest.raises(KeyError, match="belly"):
        sensor.region_force(data, "belly")


def test_counts_rise_with_force():
    totals = []
    for force in (1.0, 2.0, 4.0):  # a 12 mm probe loads about one taxel: stay below 255
        frame = _press("central_back", 2, 4, force)
        r = LAYOUT.regions[LAYOUT.region_names.index("central_back")]
        totals.append(frame[r.device][list(r.channels)].sum())
    assert totals[0] < totals[1] < totals[2], totals
    # the ADC is linear below saturation: doubling the force roughly doubles the counts
    assert 1.5 < totals[2] / totals[1] < 2.5, totals


def test_adc_baseline_noise_and_saturation():
    model, data, _, _ = _scene()
    sensor = SkinSensor(model, LAYOUT, skin_meshes(LAYOUT), ADCModel(noise_std=1.0))
    sensor.new_episode(np.random.default_rng(0))
    a = sensor.read(data)
    assert all(v.dtype == np.uint8 and v.shape == (256,) for v in a.values())
    base = sensor.baseline["torso"]
    assert 0 < base.mean() < ADCModel().baseline_max  # offsets present without contact
    assert np.abs(a["torso"] - np.rint(base)).max() <= 5  # only noise on top
    sensor.new_episode(np.random.default_rng(1))
    assert not np.allclose(sensor.baseline["torso"], base)  # fresh offsets per episode
    huge = _press("central_back", 2, 4, force=200.0, seconds=0.3)
    assert huge["torso"].max() == 255  # saturates, never wraps


def test_unknown_region_is_a_clear_error():
    from univlat.sim.skin import SkinGeometryError
    from univlat.tactile.layout import Device, Region, SkinLayout

    layout = SkinLayout("x", (Device("torso", 8),), (Region("belly", "torso", "patch", (2, 2),
                                                            (0, 1, 2, 3)),))
    with pytest.raises(SkinGeometryError, match="belly"):
        skin_meshes(layout)
