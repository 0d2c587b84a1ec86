"""Frames and videos: a caption bar, and MP4 writing that never leaves a half-written file behind.

In the lowest room so that data replay, evaluation and the agent demo write videos the same way."""

from __future__ import annotations

import os
from pathlib import Path

import imageio.v2 as imageio
import numpy as np
from PIL import Image, ImageDraw


class VideoWriter:
    """Collects ``(H, W, 3)`` uint8 frames and writes an H.264 MP4 on :meth:`close`.

    Frames are encoded into ``<path>.partial.mp4`` and renamed when complete, so a crash or a
    kill leaves either the previous file or nothing, never a truncated video.
    """

    def __init__(self, path: str | Path, fps: int = 10):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.path.with_name(self.path.stem + ".partial.mp4")
        self._writer = imageio.get_writer(
            self._tmp, fps=fps, codec="libx264", quality=7, macro_block_size=8,
            ffmpeg_log_level="error",
        )
        self.n_frames = 0

    def add(self, frame: np.ndarray) -> None:
        frame = np.asarray(frame)
        if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
            raise ValueError(f"frames must be (H, W, 3) uint8, got {frame.shape} {frame.dtype}")
        self._writer.append_data(frame)
        self.n_frames += 1

    def close(self) -> Path:
        self._writer.close()
        os.replace(self._tmp, self.path)
        return self.path

    def __enter__(self) -> "VideoWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self._writer.close()
            self._tmp.unlink(missing_ok=True)


def caption(frame: np.ndarray, text: str) -> np.ndarray:
    """Frame with a black caption bar of ``text`` above it."""
    H, W, _ = frame.shape
    bar = Image.new("RGB", (W, 24), (0, 0, 0))
    ImageDraw.Draw(bar).text((6, 6), text, fill=(255, 255, 255))
    return np.concatenate([np.asarray(bar), frame], axis=0)
