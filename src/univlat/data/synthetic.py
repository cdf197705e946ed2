"""A synthetic tactile-as-instruction task: touch on the back means "walk", release means "stop".

Only touch carries the instruction: the images (a drifting random scene) and the proprio (a
slowly wandering arm posture) are independent of it, so a policy without touch cannot do better
than guessing the majority command. Distractor contacts on the arms and chest mean nothing,
so a policy must tell *where* it is touched, not only *whether*.

Tactile features are already in the preprocessed layout of the JQ garment (see
`config.JQ_REGION_DIMS`): 112 torso taxels in six patches, two sleeves pooled to 16 axial rings.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from univlat.config import JQ_REGION_DIMS, JQ_REGION_NAMES
from univlat.data.episodes import Episode

BACKTAP_INSTRUCTION = ("Walk forward while you feel continuous contact or pushing on your back, "
                       "and stop when the contact is released.")
FPS = 50
_OFFSETS = dict(zip(JQ_REGION_NAMES, np.cumsum((0, *JQ_REGION_DIMS[:-1])), strict=True))
_GRIDS = {"chest": (6, 8), "central_back": (5, 8), "left_upper_back": (2, 4),
          "right_upper_back": (2, 4), "left_shoulder": (1, 4), "right_shoulder": (1, 4),
          "left_arm": (16, 1), "right_arm": (16, 1)}


@dataclass(frozen=True)
class BackTapTask:
    """Motion tokens of the two commands, fixed by `token_seed` so every split shares them."""

    token_seed: int = 7
    action_dim: int = 64
    state_dim: int = 46

    @property
    def tokens(self) -> tuple[np.ndarray, np.ndarray]:
        rng = np.random.default_rng(self.token_seed)
        walk = rng.uniform(-0.8, 0.8, self.action_dim).astype(np.float32)
        stand = rng.uniform(-0.8, 0.8, self.action_dim).astype(np.float32)
        return walk, stand

    def is_walk(self, token: np.ndarray) -> np.ndarray:
        """Which command a (..., Da) motion token is closer to."""
        walk, stand = self.tokens
        return (np.linalg.norm(token - walk, axis=-1) < np.linalg.norm(token - stand, axis=-1))


def _blob(grid: tuple[int, int], center: tuple[float, float], sigma: float) -> np.ndarray:
    r, c = np.meshgrid(np.arange(grid[0]), np.arange(grid[1]), indexing="ij")
    return np.exp(-((r - center[0]) ** 2 + (c - center[1]) ** 2) / (2 * sigma**2)).ravel()


def _intervals(rng: np.random.Generator, T: int, n: int, min_len: int, max_len: int,
               min_gap: int) -> list[tuple[int, int]]:
    out, t = [], int(rng.integers(10, 40))
    for _ in range(n):
        length = int(rng.integers(min_len, max_len))
        if t + length >= T - 5:
            break
        out.append((t, t + length))
        t += length + int(rng.integers(min_gap, 2 * min_gap))
    return out


def _envelope(T: int, intervals: list[tuple[int, int]], ramp: int = 3) -> np.ndarray:
    """0..1 contact envelope with short on/off ramps (a hand does not press instantly)."""
    env = np.zeros(T, np.float32)
    for a, b in intervals:
        env[a:b] = 1.0
        for k in range(ramp):
            if a + k < T:
                env[a + k] = min(env[a + k], (k + 1) / (ramp + 1))
            if b + k < T:
                env[b + k] = max(env[b + k], 1 - (k + 1) / (ramp + 1))
    return env


def _scene(rng: np.random.Generator, T: int, size: int, views: int) -> np.ndarray:
    """A drifting random scene, unrelated to touch: (T, V, H, W, 3) uint8."""
    img = np.empty((T, views, size, size, 3), np.uint8)
    bg = rng.integers(40, 200, 3)
    rects = [(rng.uniform(0, size, 2), rng.uniform(-0.3, 0.3, 2), rng.integers(6, 20, 2),
              rng.integers(0, 255, 3)) for _ in range(3)]
    for t in range(T):
        frame = np.broadcast_to(bg, (size, size + 4, 3)).copy()
        for pos, vel, (h, w), color in rects:
            y, x = ((pos + vel * t) % size).astype(int)
            frame[y : y + h, x : x + w] = color
        for v in range(views):  # stereo: the right view sees the scene shifted
            img[t, v] = frame[:, 2 * v : 2 * v + size]
    return img


def make_backtap_episode(rng: np.random.Generator, task: BackTapTask, frames: int = 250,
                         image_size: int = 64, views: int = 2) -> Episode:
    T = frames
    walk, stand = task.tokens
    F = sum(JQ_REGION_DIMS)
    tactile = np.abs(rng.normal(0, 0.01, (T, F))).astype(np.float32)  # residual sensor noise

    def press(region: str, env: np.ndarray, center, sigma: float, amp: float) -> None:
        lo, grid = _OFFSETS[region], _GRIDS[region]
        pattern = _blob(grid, center, sigma).astype(np.float32)
        jitter = 1 + 0.1 * rng.standard_normal((T, 1)).astype(np.float32)
        tactile[:, lo : lo + pattern.size] += amp * env[:, None] * pattern[None] * jitter

    back = _intervals(rng, T, int(rng.integers(1, 4)), 30, 70, 20)
    touch_env = _envelope(T, back)
    press("central_back", touch_env, (rng.uniform(1, 3), rng.uniform(2, 5)), 1.3,
          rng.uniform(0.5, 1.0))
    if rng.random() < 0.5:
        side = "left_upper_back" if rng.random() < 0.5 else "right_upper_back"
        press(side, touch_env, (0.5, rng.uniform(0, 3)), 1.2, rng.uniform(0.1, 0.4))
    for region in ("left_arm", "right_arm", "chest"):  # distractor contacts: no meaning
        if rng.random() < 0.5:
            env = _envelope(T, _intervals(rng, T, int(rng.integers(1, 3)), 20, 60, 15))
            center = (rng.uniform(2, 13), 0) if region.endswith("arm") else \
                (rng.uniform(1, 4), rng.uniform(1, 6))
            press(region, env, center, 1.5, rng.uniform(0.4, 1.0))
    np.clip(tactile, 0, None, out=tactile)

    touch = touch_env >= 0.5
    blend = np.convolve(touch.astype(np.float32), np.ones(5) / 5, mode="full")[:T]  # 0.1 s ramp
    action = stand[None] + blend[:, None] * (walk - stand)[None]
    action += rng.normal(0, 0.01, action.shape).astype(np.float32)

    state = np.zeros((T, task.state_dim), np.float32)
    drift = np.cumsum(rng.normal(0, 0.01, (T, 29)), axis=0)
    state[:, :29] = rng.uniform(-0.3, 0.3, 29) + drift  # 29 body joints, wandering posture
    state[:, 43:46] = np.array([0.0, 0.0, -1.0]) + rng.normal(0, 0.01, (T, 3))  # gravity
    # dims 29..42 are the hand-interface placeholders, constant zero as on the real robot
    return Episode(
        instruction=BACKTAP_INSTRUCTION, state=state, action=action.astype(np.float32),
        tactile=tactile, images=_scene(rng, T, image_size, views),
        extras={"touch": touch}, task="back_tap_walking",
    )


def make_backtap_episodes(n: int, seed: int = 0, frames: int = 250, image_size: int = 64,
                          views: int = 2, task: BackTapTask | None = None) -> list[Episode]:
    rng = np.random.default_rng(seed)
    task = task or BackTapTask()
    return [make_backtap_episode(rng, task, frames, image_size, views) for _ in range(n)]


def raw_skin_frames(tactile: np.ndarray, layout, baseline: float = 12.0, gain: float = 200.0,
                    rng: np.random.Generator | None = None) -> dict[str, np.ndarray]:
    """Region features (T, F) back to raw 8-bit device counts, as a garment would record them:
    patches taxel by taxel, a sleeve's axial profile spread around its circumference."""
    rng = rng or np.random.default_rng(0)
    T = len(tactile)
    out = {d.name: np.full((T, d.channels), baseline, np.float32) for d in layout.devices}
    lo = 0
    for region in layout.regions:
        f = tactile[:, lo : lo + region.feature_dim] * gain
        lo += region.feature_dim
        if region.kind == "sleeve":
            f = np.repeat(f, region.grid[1], axis=1)  # (T, axial * circumferential)
        out[region.device][:, list(region.channels)] += f
    return {k: np.clip(v + rng.normal(0, 1.0, v.shape), 0, 255).round().astype(np.uint8)
            for k, v in out.items()}
