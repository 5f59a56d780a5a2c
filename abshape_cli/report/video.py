"""Videos of an agent's episodes from rendered RGB frames: ``.gif`` through Pillow (matplotlib's
dependency, always installed), ``.mp4`` (H.264) through imageio and imageio-ffmpeg, the optional extra
``abshape[video]``. :func:`video_problem` says, without importing either, what stops a path."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

from abshape_cli.errors import AbshapeError

FORMATS = (".mp4", ".gif")


def video_problem(path: Path) -> str | None:
    """Why ``--video path`` cannot be written (a one-line reason), or None."""
    suffix = path.suffix.lower()
    if suffix not in FORMATS:
        return f"--video {path}: write a {' or a '.join(FORMATS)} file"
    if suffix == ".mp4" and not all(importlib.util.find_spec(m) for m in ("imageio", "imageio_ffmpeg")):
        return (f"--video {path} needs imageio and imageio-ffmpeg: pip install 'abshape[video]' "
                "(or write a .gif, which needs nothing more)")
    if path.exists() and path.is_dir():
        return f"--video {path} is a folder; give a file name"
    if not path.parent.exists() or not path.parent.is_dir():
        return f"--video {path}: no folder {path.parent}"
    return None


class Video:
    """Frames appended one by one, written on :meth:`close`; ``.gif`` frames are kept palette-quantised (a
    byte a pixel), ``.mp4`` frames go straight to ffmpeg."""

    def __init__(self, path: Path, fps: int):
        self.path, self.fps = path, fps
        self.frames: list = []
        self.writer = None
        self.count = 0
        if path.suffix.lower() == ".mp4":
            import imageio.v2 as imageio

            # macro_block_size 1: frames of any size (CarRacing's), no rescaling
            self.writer = imageio.get_writer(path, fps=fps, codec="libx264", macro_block_size=1,
                                             pixelformat="yuv420p", ffmpeg_log_level="error")

    def append(self, frame: np.ndarray) -> None:
        frame = np.ascontiguousarray(np.asarray(frame, dtype=np.uint8)[..., :3])
        if self.writer is not None:
            self.writer.append_data(_even(frame))
        else:
            from PIL import Image

            self.frames.append(Image.fromarray(frame).quantize(colors=256))
        self.count += 1

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            return
        if not self.frames:
            raise AbshapeError(f"no frames to write to {self.path}")
        first, *rest = self.frames
        first.save(self.path, save_all=True, append_images=rest, duration=max(1, round(1000 / self.fps)), loop=0)


def _even(frame: np.ndarray) -> np.ndarray:
    """yuv420p needs even sides: a frame of odd height or width loses its last row or column."""
    h, w = frame.shape[:2]
    return frame[:h - h % 2, :w - w % 2]


def open_video(path: Path, fps: int) -> Video:
    """A :class:`Video` at ``path``, or a one-line error why it cannot be written."""
    problem = video_problem(path)
    if problem:
        raise AbshapeError(problem)
    return Video(path, fps)
