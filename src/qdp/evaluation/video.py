"""MP4 writing that never leaves a half-written file behind."""

from __future__ import annotations

import os
from pathlib import Path

import imageio.v2 as imageio
import numpy as np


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


def write_json_atomic(path: str | Path, obj) -> Path:
    """Write JSON to ``path`` through a temporary file and a rename."""
    import json

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=False) + "\n")
    os.replace(tmp, path)
    return path
