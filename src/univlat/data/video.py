"""Video files of LeRobot datasets, through PyAV (its wheels bundle FFmpeg: AV1 and H.264 offline).

LeRobot v3.0 concatenates episodes in one file per chunk; an episode is the frames whose
timestamps fall in [from_timestamp, to_timestamp).
"""

from __future__ import annotations

import contextlib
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


class VideoStreamWriter:
    """One video file written episode after episode: frames are encoded as they come, so a
    writer holds one episode, never the file. Frame k gets timestamp k / fps."""

    def __init__(self, path: str | Path, fps: int, codec: str = DEFAULT_CODEC,
                 crf: int = 30) -> None:
        self.path, self.fps, self.codec, self.crf = Path(path), fps, codec, crf
        self.frames = 0
        self.bytes = 0  # encoded bytes muxed so far
        self.encoded = 0  # frames muxed so far: the encoder holds some of `frames` back
        self._container = self._stream = None
        self._size: tuple[int, int] | None = None

    def _open(self, H: int, W: int) -> None:
        av = _av()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # a keyframe every 2 frames, LeRobot's default for every codec: a reader that seeks
        # (LeRobot's, per window; ours, per 50-frame segment) decodes at most one frame it
        # does not need
        options = {"crf": str(self.crf), "g": "2"}
        self._container = av.open(str(self.path), "w")
        self._stream = self._container.add_stream(self.codec, rate=self.fps, options=options)
        self._stream.width, self._stream.height, self._stream.pix_fmt = W, H, "yuv420p"
        self._stream.time_base = Fraction(1, self.fps)
        self._size = (H, W)

    def write(self, frames: np.ndarray, keyframe_first: bool = False) -> None:
        """Encode frames; `keyframe_first` makes the first one a keyframe, so that a reader
        seeking to it decodes nothing before it."""
        av = _av()
        frames = np.asarray(frames)
        if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
            raise ValueError(f"video frames: expected uint8 (T, H, W, 3), got {frames.dtype} "
                             f"{frames.shape}")
        if self._container is None:
            self._open(*frames.shape[1:3])
        elif frames.shape[1:3] != self._size:
            raise ValueError(f"{self.path}: frames are {frames.shape[1]}x{frames.shape[2]}, the "
                             f"file's earlier frames {self._size[0]}x{self._size[1]}")
        for n, frame_rgb in enumerate(frames):
            frame = av.VideoFrame.from_ndarray(frame_rgb, format="rgb24")
            frame.pts = self.frames
            if keyframe_first and n == 0:
                frame.pict_type = av.video.frame.PictureType.I
            self.frames += 1
            self._mux(self._stream.encode(frame))

    def _mux(self, packets) -> None:
        for packet in packets:
            self.bytes += packet.size
            self.encoded += 1
            self._container.mux(packet)

    def close(self) -> dict:
        """Flush the encoder; LeRobot's `info` block for the feature."""
        if self._container is None:
            raise ValueError(f"{self.path}: no frames written")
        self._mux(self._stream.encode())
        self._container.close()
        self._container = None
        H, W = self._size
        return {"video.height": H, "video.width": W,
                "video.codec": self.codec.removeprefix("lib"), "video.pix_fmt": "yuv420p",
                "video.is_depth_map": False, "video.fps": self.fps, "video.channels": 3,
                "has_audio": False}

    def abort(self) -> None:
        if self._container is not None:
            # a failed encoder may refuse to close; the file is dropped anyway
            with contextlib.suppress(Exception):
                self._container.close()
            self._container = None


def encode_video(path: str | Path, frames: np.ndarray, fps: int, codec: str = DEFAULT_CODEC,
                 crf: int = 30) -> dict:
    """Write (T, H, W, 3) uint8 frames; returns LeRobot's `info` block for the feature."""
    writer = VideoStreamWriter(path, fps, codec, crf)
    writer.write(frames)
    return writer.close()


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
                # one swscale thread: its thread pool deadlocks in a forked data-loader
                # worker once the parent has converted a frame
                out.append(frame.to_ndarray(format="rgb24", threads=1))
    except av.error.FFmpegError as err:
        raise VideoError(f"{path}: cannot decode ({err})") from err
    if expected is not None and len(out) != expected:
        raise VideoError(f"{path}: expected {expected} frames in [{start:.3f}, {end}), "
                         f"decoded {len(out)} (truncated or corrupted file?)")
    if not out:
        raise VideoError(f"{path}: no frames in [{start:.3f}, {end})")
    return np.stack(out)
