"""A CPU-friendly simulated G1 with whole-body skin: the paper's five tasks, scripted experts,
closed-loop evaluation. Needs the `sim` extra (MuJoCo).

MuJoCo picks its OpenGL backend when it is first imported; headless offscreen rendering needs
EGL (or OSMesa), so EGL is the default here unless MUJOCO_GL is already set.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

try:
    import mujoco  # noqa: F401
except ImportError as err:  # pragma: no cover - depends on the install
    raise ImportError("univlat.sim needs MuJoCo: pip install 'univlat[sim]'") from err
