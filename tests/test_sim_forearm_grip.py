"""The squeeze grip engages only on a sustained two-arm squeeze, lets go when either arm eases,
and pulls the held body back to where the arms took it."""

from __future__ import annotations

from types import SimpleNamespace

import mujoco
import numpy as np

from univlat.sim.tasks.forearm_grip import ENGAGE_S, GRIP_KP, GRIP_N, ForearmGrip

_SCENE = """
<mujoco>
  <option gravity="0 0 0"/>
  <worldbody>
    <body name="box" pos="0 0 1"><freejoint/><geom type="box" size=".1 .1 .1" mass="1"/></body>
    <body name="left" pos="0 .2 1"><freejoint/><geom type="capsule" size=".03 .1" mass="1"/></body>
    <body name="right" pos="0 -.2 1"><freejoint/><geom type="capsule" size=".03 .1" mass="1"/>
    </body>
  </worldbody>
</mujoco>
"""


def _env() -> tuple[SimpleNamespace, ForearmGrip]:
    model = mujoco.MjModel.from_xml_string(_SCENE)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    env = SimpleNamespace(model=model, data=data, time=0.0)
    return env, ForearmGrip(model.body("box").id, [model.body("left").id,
                                                     model.body("right").id])


def _squeeze(env: SimpleNamespace, grip: ForearmGrip, left: float, right: float,
             seconds: float, dt: float = 0.02) -> None:
    for _ in range(round(seconds / dt)):
        env.time += dt
        grip.update(env, left, right)


def test_engages_only_after_both_arms_squeeze_long_enough() -> None:
    env, grip = _env()
    _squeeze(env, grip, GRIP_N, 0.5 * GRIP_N, 1.0)
    assert not grip.engaged  # one arm alone never lifts the box
    _squeeze(env, grip, GRIP_N, GRIP_N, ENGAGE_S - 0.04)
    assert not grip.engaged
    _squeeze(env, grip, GRIP_N, GRIP_N, 0.06)
    assert grip.engaged


def test_a_break_in_the_squeeze_restarts_the_clock() -> None:
    env, grip = _env()
    _squeeze(env, grip, GRIP_N, GRIP_N, ENGAGE_S - 0.04)
    _squeeze(env, grip, GRIP_N, 0.0, 0.02)
    _squeeze(env, grip, GRIP_N, GRIP_N, ENGAGE_S - 0.04)
    assert not grip.engaged


def test_lets_go_below_a_third_and_clears_its_forces() -> None:
    env, grip = _env()
    _squeeze(env, grip, GRIP_N, GRIP_N, 0.3)
    grip.apply(env)
    _squeeze(env, grip, GRIP_N, 0.4 * GRIP_N, 0.02)
    assert grip.engaged  # 0.4 x GRIP_N still holds: the release is below a third
    _squeeze(env, grip, GRIP_N, 0.3 * GRIP_N, 0.02)
    assert not grip.engaged
    assert not env.data.xfrc_applied.any()
    grip.apply(env)
    assert not env.data.xfrc_applied.any()


def test_the_spring_pulls_the_body_back_and_the_arms_take_the_reaction() -> None:
    env, grip = _env()
    _squeeze(env, grip, GRIP_N, GRIP_N, 0.3)
    d, box = env.data, grip.body
    d.qpos[2] -= 0.01  # the box slips 1 cm down out of the arms' hold
    mujoco.mj_forward(env.model, d)
    grip.apply(env)
    force = d.xfrc_applied[box, :3]
    np.testing.assert_allclose(force, [0.0, 0.0, 2 * GRIP_KP * 0.01], atol=1e-6)
    arms = d.xfrc_applied[grip.forearms, :3]
    np.testing.assert_allclose(arms.sum(axis=0), -force, atol=1e-6)
