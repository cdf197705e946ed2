"""A CPU-friendly simulated G1 with whole-body skin: the paper's five tasks, scripted experts,
closed-loop evaluation. Needs the `sim` extra (MuJoCo, gymnasium). Importing this package
registers the tasks as `univlat/<Task>-v0` Gymnasium environments (`univlat.sim.gym_env`).

MuJoCo picks its OpenGL backend when it is first imported; headless offscreen rendering needs
EGL (or OSMesa), so EGL is the default here unless MUJOCO_GL is already set.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

try:
    import mujoco  # noqa: F401
except ImportError as err:  # pragma: no cover - depends on the install
    raise ImportError("univlat.sim needs MuJoCo: pip install 'univlat[sim]'") from err

try:
    import gymnasium  # noqa: F401
except ImportError:  # pragma: no cover - an install from before gymnasium joined the extra
    pass
else:
    from univlat.sim.gym_env import register_envs

    register_envs()
