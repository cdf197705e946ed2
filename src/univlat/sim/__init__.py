"""A CPU-friendly simulated G1 with whole-body skin: the paper's five tasks, scripted experts,
closed-loop evaluation. Needs the `sim` extra (MuJoCo)."""

try:
    import mujoco  # noqa: F401
except ImportError as err:  # pragma: no cover - depends on the install
    raise ImportError("univlat.sim needs MuJoCo: pip install 'univlat[sim]'") from err
