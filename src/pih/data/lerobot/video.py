"""The wrist camera as MP4 files with PyAV: episodes back to back, lossless, and read back by timestamp.

Codec: H.264 through ``libx264rgb`` at ``qp=0`` on RGB (stored as planar ``gbrp``), keyframe
every :data:`GOP` frames as LeRobot does for random access. It is lossless: on the real 60x60
demos of ``tests/conftest.py`` every decoded pixel equals the recorded one (measured per-pixel
error 0; :data:`MAX_PIXEL_ERROR`, asserted by ``tests/test_lerobot.py``), at about 0.6 kB a frame.
LeRobot's own default (``libsvtav1``, ``yuv420p``, crf 30) halves the size but on the same frames
errs by up to 228 levels (mean 3.9): 4:2:0 chroma on a 60x60 image smears every edge; even
``libx264`` ``yuv444p`` crf 0 errs by up to 2 levels (RGB -> YCbCr rounding). The price of
lossless: High 4:4:4 RGB H.264 plays in FFmpeg-based decoders (PyAV, torchcodec, torchvision;
what LeRobot decodes with), not in web browsers.

Frame ``k`` of a file has presentation time ``k / fps`` s; an episode's frames are the file's frames
from its ``from_timestamp`` to its ``to_timestamp`` (exclusive), so frame ``j`` of the episode is at
``from_timestamp + j / fps``, as LeRobot queries it.
"""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import numpy as np

from pih.data.lerobot.layout import VIDEO_PATH, file_indices
from pih.errors import PihError

CODEC = "libx264rgb"
INPUT_FORMAT = "rgb24"
GOP = 2
"""Frames between keyframes (LeRobot's ``g=2``)."""
OPTIONS = {"qp": "0", "g": str(GOP)}
MAX_PIXEL_ERROR = 0
"""Largest |decoded - recorded| pixel difference of the written videos, uint8 levels (lossless)."""
TOLERANCE_S = 1e-4
"""How far a decoded frame's time may lie from the time it is looked up at, s (LeRobot's ``tolerance_s``)."""


class VideoWriter:
    """Write one video feature's episodes into ``videos/<key>/chunk-*/file-*.mp4`` under ``root``.

    Frames are (T, H, W, 3) uint8 RGB. A new file starts before an episode once the current file
    holds ``file_bytes`` of encoded video (so a file exceeds the limit by at most one episode);
    file ``n`` goes to chunk ``n // chunks_size``.
    """

    def __init__(self, root: Path, key: str, fps: int, size: int, file_bytes: int, chunks_size: int) -> None:
        self.root, self.key, self.fps, self.size = root, key, fps, size
        self.file_bytes, self.chunks_size = file_bytes, chunks_size
        self.paths: list[Path] = []
        """Every file written, in order."""
        self._container: Any = None
        self._stream: Any = None
        self._frames = 0
        self._bytes = 0

    def add_episode(self, frames: np.ndarray) -> dict[str, float | int]:
        """Append one episode; returns its ``chunk_index``, ``file_index``, ``from_timestamp`` and
        ``to_timestamp`` (s, within its file)."""
        if self._container is None or self._bytes >= self.file_bytes:
            self._open_next()
        start = self._frames
        for image in frames:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format=INPUT_FORMAT)
            frame.pts, frame.time_base = self._frames, Fraction(1, self.fps)
            self._mux(self._stream.encode(frame))
            self._frames += 1
        chunk, file = file_indices(len(self.paths) - 1, self.chunks_size)
        return {"chunk_index": chunk, "file_index": file, "from_timestamp": start / self.fps,
                "to_timestamp": self._frames / self.fps}

    def close(self) -> None:
        """Flush the encoder and close the current file."""
        if self._container is not None:
            self._mux(self._stream.encode(None))
            self._container.close()
            self._container = None

    def _open_next(self) -> None:
        self.close()
        if CODEC not in av.codecs_available:
            raise PihError(f"this PyAV build has no {CODEC} encoder (FFmpeg without x264); install the PyAV wheel "
                           "from PyPI (pip install av)")
        chunk, file = file_indices(len(self.paths), self.chunks_size)
        path = self.root / VIDEO_PATH.format(video_key=self.key, chunk_index=chunk, file_index=file)
        path.parent.mkdir(parents=True, exist_ok=True)
        self._container = av.open(str(path), "w", format="mp4")
        self._stream = self._container.add_stream(CODEC, rate=self.fps, options=dict(OPTIONS))
        self._stream.width = self._stream.height = self.size
        self._stream.pix_fmt = INPUT_FORMAT
        self.paths.append(path)
        self._frames = self._bytes = 0

    def _mux(self, packets: list[Any]) -> None:
        for packet in packets:
            self._bytes += packet.size
            self._container.mux(packet)


def video_info(path: Path) -> dict[str, Any]:
    """The ``info`` block of a video feature in ``info.json``, read from the file as LeRobot does."""
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        return {
            "video.height": stream.height, "video.width": stream.width, "video.codec": stream.codec.canonical_name,
            "video.pix_fmt": stream.pix_fmt, "video.is_depth_map": False, "video.fps": int(stream.base_rate),
            "video.channels": _channels(stream.pix_fmt), "has_audio": len(container.streams.audio) > 0,
        }


def _channels(pix_fmt: str) -> int:
    if "gray" in pix_fmt:
        return 1
    return 4 if any(tag in pix_fmt for tag in ("rgba", "yuva", "gbrap", "argb", "bgra")) else 3


class VideoReader:
    """Frames of episodes from MP4 files, by timestamp; keeps the last file open (episodes are
    read in file order, so each file is opened once)."""

    def __init__(self) -> None:
        self._path: Path | None = None
        self._container: Any = None

    def frames(self, path: Path, start_s: float, count: int, fps: int) -> np.ndarray:
        """The ``count`` frames (count, H, W, 3) uint8 RGB at ``start_s + j / fps`` s (j < count) of
        ``path``; a missing frame, or one farther than :data:`TOLERANCE_S` from its time, is a
        one-line :class:`PihError`."""
        stream = self._open(path)
        self._container.seek(int(start_s / stream.time_base), stream=stream, backward=True)  # flushes the decoder
        out: list[np.ndarray] = []
        for frame in self._container.decode(stream):
            if frame.time is None or frame.time < start_s - TOLERANCE_S:
                continue
            expected = start_s + len(out) / fps
            if abs(frame.time - expected) > TOLERANCE_S:
                raise PihError(f"video {path} has a frame at {frame.time:.4f} s where one at {expected:.4f} s "
                               f"was expected (tolerance {TOLERANCE_S} s); its timestamps do not match fps {fps}")
            out.append(frame.to_ndarray(format="rgb24"))
            if len(out) == count:
                return np.stack(out)
        raise PihError(f"video {path} ends after {len(out)} of the {count} frames from {start_s:.4f} s; "
                       "the episodes metadata and the video disagree")

    def close(self) -> None:
        """Close the open video file, if any."""
        if self._container is not None:
            self._container.close()
            self._container, self._path = None, None

    def _open(self, path: Path) -> Any:
        if path != self._path:
            self.close()
            if not path.is_file():
                raise PihError(f"video file {path} does not exist; the dataset is incomplete")
            try:
                self._container = av.open(str(path))
            except av.FFmpegError as exc:
                raise PihError(f"video file {path} cannot be read ({exc})") from exc
            if not self._container.streams.video:
                self.close()
                raise PihError(f"video file {path} has no video stream")
            self._path = path
        return self._container.streams.video[0]

    def __enter__(self) -> "VideoReader":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
