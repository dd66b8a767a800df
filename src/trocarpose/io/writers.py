"""Write frame sequences as a video file or a folder of PNGs, chosen from the path."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import TrocarposeError
from .images import opencv_path
from .frames import IMAGE_SUFFIXES, VIDEO_SUFFIXES

VIDEO_FOURCC = {".mp4": "mp4v", ".m4v": "mp4v", ".mov": "mp4v", ".avi": "MJPG"}


class ImageWriter:
    """Frames as ``folder/000000.png, 000001.png, ...`` (lossless)."""

    def __init__(self, folder: str | Path, pattern: str = "{:06d}.png"):
        self.folder = Path(folder)
        if self.folder.exists() and not self.folder.is_dir():
            raise TrocarposeError(f"{self.folder}: exists and is not a folder")
        self.folder.mkdir(parents=True, exist_ok=True)
        self.pattern = pattern
        self.count = 0

    def write(self, image: np.ndarray) -> Path:
        import cv2

        path = self.folder / self.pattern.format(self.count)
        if not cv2.imwrite(opencv_path(path), np.asarray(image)):
            raise TrocarposeError(f"{path}: cannot write image")
        self.count += 1
        return path

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class VideoWriter:
    """Frames into a video (``mp4v`` for .mp4/.mov, MJPG for .avi); size taken from the first frame."""

    def __init__(self, path: str | Path, fps: float = 30.0, size: tuple[int, int] | None = None):
        self.path = Path(path)
        self.fps = float(fps)
        if self.fps <= 0:
            raise TrocarposeError(f"fps must be positive, got {fps}")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._writer = None
        self._size: tuple[int, int] | None = None
        self.count = 0
        if size is not None:  # known frame size (W, H): open now, so a path that cannot take a video fails before any work
            self._open(*size)

    def _open(self, w: int, h: int) -> None:
        import cv2

        fourcc = cv2.VideoWriter_fourcc(*VIDEO_FOURCC.get(self.path.suffix.lower(), "mp4v"))
        self._writer = cv2.VideoWriter(opencv_path(self.path), fourcc, self.fps, (int(w), int(h)))
        if not self._writer.isOpened():
            raise TrocarposeError(f"{self.path}: cannot open a video writer")
        self._size = (int(w), int(h))

    def write(self, image: np.ndarray) -> None:
        import cv2

        img = np.asarray(image)
        if img.ndim == 2:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        h, w = img.shape[:2]
        if self._writer is None:
            self._open(w, h)
        elif (w, h) != self._size:
            raise TrocarposeError(f"{self.path}: frame {self.count} is {w}x{h}, the video is {self._size[0]}x{self._size[1]}")
        frame = np.ascontiguousarray(img.astype(np.uint8))
        try:
            self._writer.write(frame)
        except KeyboardInterrupt:  # (and SIGTERM's) raised only once the C call is back: the frame is in
            self.count += 1
            raise
        self.count += 1

    def close(self) -> None:
        if self._writer is not None:
            self._writer.release()
            self._writer = None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# Suffixes that name a file, not a folder: a path ending in one of them is a mistake, not a PNG folder.
FILE_SUFFIXES = IMAGE_SUFFIXES + VIDEO_SUFFIXES + (".gif", ".flv", ".json", ".jsonl", ".csv", ".txt")


def open_writer(path: str | Path, fps: float = 30.0, size: tuple[int, int] | None = None) -> ImageWriter | VideoWriter:
    """A VideoWriter for paths ending in .mp4/.avi/.mov/.m4v (opened at once when the frame
    ``size`` (W, H) is given), else an ImageWriter folder.

    A path that names a file type we cannot write as a video (out.gif, out.mkv, out.png...) is an
    error rather than a folder of that name, which is never what was meant."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix in VIDEO_FOURCC:
        return VideoWriter(path, fps, size)
    if suffix in FILE_SUFFIXES and not p.is_dir():
        raise TrocarposeError(f"{p}: cannot write a {suffix} video; use {', '.join(VIDEO_FOURCC)} "
                              "or a folder (one PNG per frame)")
    w = ImageWriter(path)
    # A longer earlier run's frames would outlive this run's and look like part of it; only files
    # of this writer's own naming go (anything else in the folder stays).
    for f in w.folder.glob("[0-9]" * 6 + ".png"):
        f.unlink()
    return w
