"""Video files of LeRobot datasets, through PyAV (its wheels bundle FFmpeg: AV1 and H.264 offline).

LeRobot v3.0 concatenates episodes in one file per chunk; an episode is the frames whose
timestamps fall in [from_timestamp, to_timestamp).
"""

from __future__ import annotations

import os
from fractions import Fraction
from pathlib import Path

import numpy as np

DEFAULT_CODEC = "libsvtav1"  # LeRobot's default; h264 / libx264 also work


def _av():
    try:
        import av
    except ImportError as err:
        raise ImportError("video features need PyAV: pip install 'univlat[data]'") from err
    return av


class VideoError(RuntimeError):
    pass


# libsvtav1 prints its whole configuration at info level for every file it opens
os.environ.setdefault("SVT_LOG", "1")  # errors only


def encode_video(path: str | Path, frames: np.ndarray, fps: int, codec: str = DEFAULT_CODEC,
                 crf: int = 30) -> dict:
    """Write (T, H, W, 3) uint8 frames; returns LeRobot's `info` block for the feature."""
    av = _av()
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"video frames: expected uint8 (T, H, W, 3), got {frames.dtype} "
                         f"{frames.shape}")
    T, H, W, _ = frames.shape
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    options = {"crf": str(crf), "g": "2"} if codec == "libsvtav1" else {"crf": str(crf)}
    with av.open(str(path), "w") as container:
        stream = container.add_stream(codec, rate=fps, options=options)
        stream.width, stream.height, stream.pix_fmt = W, H, "yuv420p"
        stream.time_base = Fraction(1, fps)
        for t in range(T):
            frame = av.VideoFrame.from_ndarray(frames[t], format="rgb24")
            frame.pts = t
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return {"video.height": H, "video.width": W, "video.codec": codec.removeprefix("lib"),
            "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": fps,
            "video.channels": 3, "has_audio": False}


def decode_video(path: str | Path, start: float = 0.0, end: float | None = None,
                 expected: int | None = None) -> np.ndarray:
    """Frames with start <= timestamp < end as (T, H, W, 3) uint8."""
    av = _av()
    if not Path(path).is_file():
        raise VideoError(f"{path}: video file missing")
    out = []
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            tb = float(stream.time_base)
            if start > 0:
                container.seek(int(start / tb), stream=stream, backward=True, any_frame=False)
            half = 0.5 / float(stream.average_rate or 1)
            for frame in container.decode(stream):
                ts = frame.pts * tb
                if ts < start - half:
                    continue
                if end is not None and ts >= end - half:
                    break
                out.append(frame.to_ndarray(format="rgb24"))
    except av.error.FFmpegError as err:
        raise VideoError(f"{path}: cannot decode ({err})") from err
    if expected is not None and len(out) != expected:
        raise VideoError(f"{path}: expected {expected} frames in [{start:.3f}, {end}), "
                         f"decoded {len(out)} (truncated or corrupted file?)")
    if not out:
        raise VideoError(f"{path}: no frames in [{start:.3f}, {end})")
    return np.stack(out)
