"""Frame sources: image folders, video files, live cameras and ROS 1/2 bag topics.

Every source is an iterable of :class:`Frame`.  A frame that cannot be decoded does not stop
the stream: it arrives with ``image=None`` and ``error`` set, so trackers can mark that row and
go on.  Problems with the source as a whole (missing path, empty folder, unknown topic) raise
:class:`~trocarpose.errors.TrocarposeError` when the source is opened.
"""

from __future__ import annotations

import csv
import re
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from ..errors import TrocarposeError, tell
from .images import decode_image_bytes, opencv_path, read_image_file
from .text import read_csv_text

# Every still format this OpenCV build reads (OpenEXR/HDR aside: float radiance, off by default).
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".jfif", ".bmp", ".tif", ".tiff", ".webp", ".avif", ".gif", ".ppm",
                  ".pgm", ".pbm", ".pnm", ".jp2", ".sr", ".ras")
# Photo formats this OpenCV build cannot read (phones' HEIF, cameras' raw files): a folder's
# files of these kinds are named once rather than skipped without a word.
UNREADABLE_PHOTO_SUFFIXES = (".heic", ".heif", ".dng", ".cr2", ".cr3", ".nef", ".arw", ".orf", ".rw2", ".raf")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".webm", ".mpg", ".mpeg", ".wmv")
DEFAULT_FPS = 30.0


def checked_fps(fps: float | None) -> float | None:
    """A user's frame rate (None: not given); 0, negative or NaN is an error, not a silent default."""
    if fps is None:
        return None
    if not (np.isfinite(fps) and fps > 0):
        raise TrocarposeError(f"--fps must be a positive number of frames per second, got {fps}")
    return float(fps)


@dataclass
class Frame:
    """One image of a stream.

    index: 0-based position in the stream; timestamp_s: capture time [s] on the source's clock;
    image: (H, W, 3) BGR uint8, or None when it could not be read; name: file name, or
    ``"frame_000017"``-style for streams; error: why ``image`` is None (one line), else None;
    wall_time_s: the host's Unix time [s] when the source got the image (a live camera: when the
    driver handed it over, which a pipeline that falls behind reads later), or None where the
    source does not say (the reader of the frame then stamps when it took it).
    """

    index: int
    timestamp_s: float
    image: np.ndarray | None
    name: str
    error: str | None = None
    wall_time_s: float | None = None

    @property
    def ok(self) -> bool:
        return self.image is not None


class FrameSource(ABC):
    """An iterable of :class:`Frame` with an optional known length.

    ``len(source)`` works when the number of frames is known beforehand (folders, most videos,
    bags) and raises TypeError otherwise (live cameras); ``source.length`` is the same as
    ``int | None``.  Sources are context managers; iterate a source once.
    """

    spec: str = ""

    @property
    def length(self) -> int | None:
        return None

    def __len__(self) -> int:
        n = self.length
        if n is None:
            raise TypeError(f"{type(self).__name__} has no known length")
        return n

    @abstractmethod
    def __iter__(self) -> Iterator[Frame]: ...

    def close(self) -> None:
        """Release the underlying file or device (idempotent)."""

    def __enter__(self) -> "FrameSource":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.spec!r})"


class BitDepth:
    """The bit depth of one stream's 16-bit frames: the deepest any frame has shown so far.

    Judged per frame, a 12-bit camera's frame whose pixels all stay under 1024 (the lamp dimmed, a
    dark moment) would read as 10-bit and come out four times brighter than the frame before; the
    detector would see the scene flash.  A stream's depth only grows, so its brightness stays put
    once one bright frame has been seen."""

    def __init__(self) -> None:
        self.bits = 0

    def __call__(self, bits: int) -> int:
        self.bits = max(self.bits, int(bits))
        return self.bits


def uint16_to_uint8(img: np.ndarray, depth: BitDepth | None = None) -> np.ndarray:
    """16-bit pixels -> 8 bits, from the image's own bit depth (or its stream's, ``depth``).

    Machine-vision cameras store 10-, 12- or 14-bit pixels right-aligned in 16-bit files; a fixed
    >> 8 would make a 12-bit frame nearly black.  The depth is the pixel maximum's, rounded up to
    an even number of bits, so a full-range 16-bit image keeps >> 8."""
    bits = int(img.max()).bit_length() if img.size else 16
    bits = min(16, bits + (bits % 2))
    if depth is not None:
        bits = depth(bits)
    return (img >> max(0, bits - 8)).astype(np.uint8)


def blank_problem(image: np.ndarray) -> str | None:
    """Why an image holds no picture at all (every pixel within 2 grey levels of one value: a
    capture card's "no signal" frame, a closed shutter, a black dropped frame), or None.  Such a
    frame shows no trocar, and saying so tells "no signal" from "no trocar in view"."""
    img = np.asarray(image)
    if img.size == 0:
        return "empty image"
    flat = img.reshape(img.shape[0], img.shape[1], -1)

    def extremes(a):  # per channel: a grabber's blue "no signal" screen is one colour, not one grey
        a = a.reshape(-1, a.shape[-1])
        return a.min(axis=0).astype(int), a.max(axis=0).astype(int)

    # a picture differs somewhere on a coarse grid; only a blank one is read whole
    for part in (flat[::16, ::16], flat):
        lo, hi = extremes(part)
        if int((hi - lo).max()) > 2:
            return None
    if len(set(lo.tolist())) == 1 and len(set(hi.tolist())) == 1:  # grey (or one channel)
        return f"blank frame (every pixel {lo[0]}{'' if lo[0] == hi[0] else f'-{hi[0]}'}): no picture from the camera?"
    colour = tuple(int(v) for v in np.round((lo + hi) / 2.0))
    return f"blank frame (every pixel the colour {colour}): no picture from the camera?"


def to_bgr8(image: np.ndarray, depth: BitDepth | None = None) -> np.ndarray:
    """Any OpenCV-decoded image (gray, BGRA, 16-bit) -> (H, W, 3) BGR uint8; a frame of a stream
    passes the stream's ``depth`` (see :class:`BitDepth`)."""
    import cv2

    img = np.asarray(image)
    if img.dtype == np.uint16:
        img = uint16_to_uint8(img, depth)
    elif np.issubdtype(img.dtype, np.floating):
        # 0-1 or 0-255 floats; anything else (NaN, HDR radiance, negative) has no 8-bit meaning
        if not np.all(np.isfinite(img)):
            raise ValueError("pixels are NaN or inf")
        lo, hi = (float(img.min()), float(img.max())) if img.size else (0.0, 0.0)
        if lo < 0.0 or hi > 255.0:
            raise ValueError(f"float pixels in [{lo:g}, {hi:g}], expected 0-1 or 0-255")
        # 0-1 data overshoots a little (a highlight after a colour or denoise step): up to 2 it is
        # 0-1 data clipped at 1, not 0-255 data that would read as an all-black frame
        img = np.clip(img * (255.0 if hi <= 2.0 else 1.0) + 0.5, 0, 255).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise ValueError(f"unsupported pixel type {img.dtype} (expected 8- or 16-bit unsigned, or float)")
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    if img.ndim == 3 and img.shape[2] == 1:
        return cv2.cvtColor(img[:, :, 0], cv2.COLOR_GRAY2BGR)
    if img.ndim == 3 and img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    if img.ndim == 3 and img.shape[2] == 3:
        return np.ascontiguousarray(img)
    raise ValueError(f"unsupported image shape {img.shape}")


def read_bgr8(path: str | Path, what: str = "image", reduce2: bool = False) -> np.ndarray:
    """An image file as (H, W, 3) BGR uint8, converted as every frame reader does (16-bit pixels by
    their bit depth, EXIF orientation ignored), or a one-line TrocarposeError naming the file.
    ``reduce2`` decodes at half size (JPEG's DCT scaling: ~3x faster).  Datasets (eval, training)
    read their images through it, so that what a model is scored and trained on is what
    ``predict`` and ``track`` see."""
    import cv2

    from .images import read_image_or_raise

    flags = (cv2.IMREAD_REDUCED_COLOR_2 if reduce2 else cv2.IMREAD_COLOR) | cv2.IMREAD_ANYDEPTH | cv2.IMREAD_IGNORE_ORIENTATION
    img = read_image_or_raise(path, what, flags)
    try:
        return to_bgr8(img)
    except ValueError as exc:
        raise TrocarposeError(f"{path}: {exc}") from None


def _number(cell: str, path: Path, line: int) -> float:
    try:
        return float(cell)
    except ValueError:
        raise TrocarposeError(f"{path}: line {line}: timestamp {cell.strip()!r} is not a number") from None


def _natural_key(name: str):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def image_files(folder: str | Path, recursive: bool = False) -> list[Path]:
    """The image files of a folder (``IMAGE_SUFFIXES``; hidden files such as macOS's ``._x.png``
    are not images) in natural name order (``2.png`` before ``10.png``).  A broken symbolic link
    with an image's name is kept, so that its reader says "broken symbolic link" rather than a frame
    vanishing (and the frames after it shifting in time)."""
    folder = Path(folder)
    found = [p for p in (folder.rglob("*") if recursive else folder.iterdir())
             if not p.name.startswith(".") and (p.is_file() or (p.is_symlink() and not p.exists()))]
    photos = [p for p in found if p.suffix.lower() in UNREADABLE_PHOTO_SUFFIXES]
    key = (str(folder.resolve()), recursive)
    if photos and key not in _NAMED_UNREADABLE:
        _NAMED_UNREADABLE.add(key)
        kinds = sorted({p.suffix.upper().lstrip(".") for p in photos})
        tell(f"note: {folder}: {len(photos)} photo(s) in a format that cannot be read here, left out "
             f"({', '.join(kinds)}; e.g. {photos[0].name}): convert them to JPEG or PNG")
    return sorted((p for p in found if p.suffix.lower() in IMAGE_SUFFIXES),
                  key=lambda p: _natural_key(p.relative_to(folder).as_posix()))


_NAMED_UNREADABLE: set = set()  # folders whose unreadable photos were already named (once per run)


def expand_image_paths(items, must_exist: bool = False) -> list[Path]:
    """Image paths from files and folders given on a command line: a folder contributes its images
    (:func:`image_files`), a file itself.  ``must_exist``: a path that does not exist is an error
    (otherwise it is kept, for a caller that reports unreadable images one by one)."""
    out: list[Path] = []
    for it in items:
        p = Path(it)
        if p.is_dir():
            found = image_files(p)
            if not found:
                raise TrocarposeError(f"{p}: folder holds no images ({', '.join(IMAGE_SUFFIXES)})")
            out += found
        elif must_exist and not p.exists():
            raise TrocarposeError(f"{p}: image not found")
        else:
            out.append(p)
    if not out:
        raise TrocarposeError("no images given")
    # One file under two spellings (a folder and a file in it, or ../ in a path) is one image: a
    # calibration would count it as two views, a prediction list it twice.
    kept, where, twice = [], {}, []
    for p in out:
        try:
            key = p.resolve()
        except (OSError, RuntimeError):  # a symlink loop: left for the reader to report
            key = p
        if key in where:
            twice.append((p, where[key]))
            continue
        where[key] = p
        kept.append(p)
    if twice:
        from .images import shown_name

        dropped, first = twice[0]
        tell(f"note: {len(twice)} image(s) given twice, read once (e.g. {shown_name(dropped)} is "
             f"{shown_name(first)}, read under that name)")
    return kept


# ---------------------------------------------------------------------------------------------
class ImageFolderSource(FrameSource):
    """Images of one folder in natural name order (``2.png`` before ``10.png``).

    Timestamps: a ``timestamps.csv`` in the folder (a ``timestamp_s`` column, optionally a
    ``name``/``filename``/``file`` column to match files; or one number per line in file order),
    else ``index / fps``.
    """

    file_names = True  # Frame.name is the image's file name: worth reporting per frame

    def __init__(self, folder: str | Path, fps: float | None = None):
        self.folder = Path(folder)
        self.spec = str(folder)
        if not self.folder.is_dir():
            raise TrocarposeError(f"{self.folder}: not a folder")
        self.files = image_files(self.folder)
        if not self.files:
            others = sorted(p.name for p in self.folder.iterdir() if p.is_file() and p.name != "timestamps.csv")
            raise TrocarposeError(
                f"{self.folder}: no images found (expected {', '.join(IMAGE_SUFFIXES)} files"
                + (f"; it holds {', '.join(others[:3])}{' ...' if len(others) > 3 else ''})" if others else ")")
            )
        self.user_fps = checked_fps(fps)
        self.fps = self.user_fps or DEFAULT_FPS
        self.timestamps = self._read_timestamps()
        if (self.folder / "timestamps.csv").exists() and len(self.timestamps) > 1:
            # the rate the frames were taken at (an overlay video of a 100 Hz folder plays at 100 fps)
            step = float(np.median(np.diff(self.timestamps)))
            if step > 0:
                self.fps = 1.0 / step

    @property
    def length(self) -> int:
        return len(self.files)

    def _read_timestamps(self) -> np.ndarray:
        path = self.folder / "timestamps.csv"
        n = len(self.files)
        if not path.exists():
            return np.arange(n) / self.fps
        if self.user_fps is not None:
            tell(f"{path.name}: the frames' times come from it; --fps {self.user_fps:g} is not used")
        text = read_csv_text(path)
        rows = [r for r in csv.reader(text.splitlines()) if r and any(c.strip() for c in r)]
        if not rows:
            raise TrocarposeError(f"{path}: empty")
        head = [c.strip().lower() for c in rows[0]]
        try:
            if "timestamp_s" in head:
                ti = head.index("timestamp_s")
                ni = next((head.index(k) for k in ("name", "filename", "file") if k in head), None)
                body = rows[1:]
                if ni is not None:
                    by_name: dict[str, float] = {}
                    for k, r in enumerate(body, start=2):
                        name = r[ni].strip()
                        if name in by_name:
                            raise TrocarposeError(f"{path}: line {k}: a second timestamp for {name}")
                        by_name[name] = _number(r[ti], path, k)
                    names = {p.name for p in self.files}
                    missing = [p.name for p in self.files if p.name not in by_name]
                    if missing:
                        raise TrocarposeError(f"{path}: no timestamp for {missing[0]} ({len(missing)} files missing)")
                    unknown = [k for k in by_name if k not in names]
                    if unknown:
                        raise TrocarposeError(f"{path}: a timestamp for {unknown[0]}, which is not an image of "
                                              f"{self.folder} ({len(unknown)} such rows)")
                    return self._checked(path, [by_name[p.name] for p in self.files])
                values = [_number(r[ti], path, k) for k, r in enumerate(body, start=2)]
            else:
                values = [_number(r[0], path, k) for k, r in enumerate(rows, start=1)]
        except IndexError:
            raise TrocarposeError(f"{path}: a row has fewer cells than the header ('timestamp_s' column)") from None
        if len(values) != n:
            raise TrocarposeError(f"{path}: {len(values)} timestamps for {n} images")
        return self._checked(path, values)

    def _checked(self, path: Path, values) -> np.ndarray:
        # The Kalman filter steps by the time between frames: a NaN or a step back would corrupt it.
        t = np.asarray(values, dtype=float)
        bad = np.flatnonzero(~np.isfinite(t))
        if bad.size:
            raise TrocarposeError(f"{path}: timestamp of {self.files[bad[0]].name} is not a number ({t[bad[0]]})")
        back = np.flatnonzero(np.diff(t) <= 0)
        if back.size:
            k = back[0] + 1
            how = "repeat" if t[k] == t[k - 1] else "go backwards"
            raise TrocarposeError(f"{path}: timestamps {how} at {self.files[k].name} "
                                  f"({t[k]:g} s after {t[k - 1]:g} s)")
        return t

    def __iter__(self) -> Iterator[Frame]:
        import cv2

        depth = BitDepth()
        for i, p in enumerate(self.files):
            img, why = read_image_file(p, cv2.IMREAD_UNCHANGED)
            if img is None:
                yield Frame(i, float(self.timestamps[i]), None, p.name, f"cannot read {p.name}: {why}")
                continue
            try:
                img = to_bgr8(img, depth)
            except ValueError as exc:
                yield Frame(i, float(self.timestamps[i]), None, p.name, f"cannot read {p.name}: {exc}")
                continue
            yield Frame(i, float(self.timestamps[i]), img, p.name, None)


# ---------------------------------------------------------------------------------------------
def _raw_jpeg_flags() -> int:
    """A video frame's pixels as stored: an EXIF orientation in an MJPEG packet (some cameras write
    one) must not turn the frame, as FFmpeg does not."""
    import cv2

    return cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION


class VideoSource(FrameSource):
    """A video file through cv2.VideoCapture; timestamps from CAP_PROP_POS_MSEC.

    A given ``fps`` times every frame as ``index / fps`` (a high-speed or time-lapse recording whose
    container states another rate); otherwise backends that report no position fall back to
    ``index / fps`` with the container's rate, or 30.  A frame that cannot be decoded is a per-frame error status
    (the frames after it still come); a file cut short ends with a status line.

    FFmpeg conceals a damaged frame (a garbage lower part, no error) and scales a frame of another
    size to the first one's, saying nothing.  Motion-JPEG files (a lab camera's AVI, an IP camera's
    dump) are therefore read as their raw JPEG packets and decoded here like image files: a
    damaged frame is a per-frame status naming libjpeg's message, and a frame of another size
    arrives at its own size, which the tracker refuses for that frame.  Other codecs are decoded
    by FFmpeg, as they are.
    """

    MAX_DAMAGED_RUN = 25  # consecutive undecodable frames after which the file is taken as ended

    def __init__(self, path: str | Path, fps: float | None = None):
        import cv2

        user_fps = checked_fps(fps)  # before opening: a bad option is the first thing to hear about
        self.path = Path(path)
        self.spec = str(path)
        if not self.path.is_file():
            raise TrocarposeError(f"{self.path}: video file not found")
        self.cap = cv2.VideoCapture(opencv_path(self.path))
        if not self.cap.isOpened():
            raise TrocarposeError(f"{self.path}: cannot open as a video")
        self.raw_jpeg = self._raw_mjpeg()
        # A first frame that cannot be decoded is a damaged frame like any other, not an unreadable
        # file: the frames after it come, with a status for each one that failed.
        self._leading: list[str | None] = []
        while True:
            ok, first, why = self._read()
            if ok and first is not None:
                break
            self._leading.append(why)
            if len(self._leading) > self.MAX_DAMAGED_RUN or (not ok and self.raw_jpeg):
                self.cap.release()
                raise TrocarposeError(f"{self.path}: video has no readable frames")
        self.user_fps = user_fps
        self._first = (first, self._msec())
        container_fps = self.cap.get(cv2.CAP_PROP_FPS)
        self.fps = user_fps or (container_fps if container_fps and container_fps > 0 else DEFAULT_FPS)
        n = int(self.cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        self._length = n if n > 0 else None

    def _raw_mjpeg(self) -> bool:
        """Switch a Motion-JPEG file to raw packets when one of its first 5 packets decodes here at
        the container's frame size.  Otherwise (packets this reader cannot decode, e.g. without
        Huffman tables where libjpeg lacks the defaults; an interlaced file's half-height fields)
        FFmpeg's decoder keeps it."""
        import cv2

        if int(self.cap.get(cv2.CAP_PROP_FOURCC) or 0).to_bytes(4, "little").upper() not in (b"MJPG", b"AVRN", b"JPEG"):
            return False
        size = (int(self.cap.get(cv2.CAP_PROP_FRAME_WIDTH) or 0), int(self.cap.get(cv2.CAP_PROP_FRAME_HEIGHT) or 0))
        good = False
        try:
            if not self.cap.set(cv2.CAP_PROP_FORMAT, -1):
                return False
            for _ in range(5):  # the first packet may be a damaged one
                ok, pkt = self.cap.read()
                if not ok or pkt is None:
                    break
                img = decode_image_bytes(np.asarray(pkt).tobytes(), _raw_jpeg_flags())[0]
                if img is not None:
                    # an interlaced capture card's packet holds two fields, of which libjpeg
                    # decodes the first (half height): FFmpeg's decoder weaves them
                    good = (img.shape[1], img.shape[0]) == size or 0 in size
                    break
        except cv2.error:
            good = False
        self.cap.release()
        self.cap = cv2.VideoCapture(opencv_path(self.path))
        if good and self.cap.set(cv2.CAP_PROP_FORMAT, -1):
            return True
        self.cap.release()
        self.cap = cv2.VideoCapture(opencv_path(self.path))
        return False

    def _read(self) -> tuple[bool, np.ndarray | None, str | None]:
        """(read ok, image or None, why it could not be decoded or None)."""
        import cv2

        ok, data = self.cap.read()
        if not ok or data is None:
            return False, None, None
        if not self.raw_jpeg:
            return True, data, None
        img, why = decode_image_bytes(np.asarray(data).tobytes(), _raw_jpeg_flags())
        return True, img, why

    @property
    def length(self) -> int | None:
        return self._length

    @property
    def frame_size(self) -> tuple[int, int] | None:
        """(width, height) of the video's first frame (later frames of another size are refused one
        by one where they can be told: Motion-JPEG)."""
        return None if self._first is None else (int(self._first[0].shape[1]), int(self._first[0].shape[0]))

    def _damaged(self, i: int, t: float, why: str | None) -> Frame:
        return Frame(i, float(t), None, f"frame_{i:06d}",
                     f"{self.path.name}: frame {i} could not be decoded ({why or 'damaged?'}); skipped")

    def __iter__(self) -> Iterator[Frame]:
        if self._first is None:
            raise TrocarposeError(f"{self.path}: a video source can be iterated only once")
        img, msec = self._first
        self._first = None
        i, last_t = 0, -np.inf
        for why in self._leading:
            last_t = i / self.fps
            yield self._damaged(i, last_t, why)
            i += 1
        while img is not None:
            t = msec / 1000.0 if msec and msec > 0 else i / self.fps
            if i > 0 and t <= last_t:  # some backends report 0 or repeat positions
                t = i / self.fps
            last_t = t
            yield Frame(i, float(t), to_bgr8(img), f"frame_{i:06d}", None)
            i += 1
            # FFmpeg fails one read for a frame it cannot decode (a damaged packet) and goes on with
            # the next, so a failure is the end only if the reads after it fail too; the frames
            # that failed before a good one get a per-frame status instead of vanishing.  A raw
            # JPEG packet that does not decode is such a frame too, with libjpeg's reason.
            failed: list[str | None] = []
            ended = False
            while True:
                ok, img, why = self._read()
                if ok and img is not None:
                    break
                img = None
                if not ok and (self.raw_jpeg or len(failed) >= self.MAX_DAMAGED_RUN):
                    ended = True
                    break
                failed.append(why)
                # FFmpeg's failed reads end a file after a long run; a raw packet that does not
                # decode is one damaged frame whatever follows (reads fail only at the end)
                if len(failed) > self.MAX_DAMAGED_RUN and not self.raw_jpeg:
                    ended = True
                    break
            if ended:
                # packets that were read but did not decode, before the end: said, not dropped
                for why in (failed if self.raw_jpeg else []):
                    last_t += 1.0 / self.fps
                    yield self._damaged(i, last_t, why)
                    i += 1
                break
            msec = self._msec()
            t_next = msec / 1000.0 if msec and msec > 0 else (i + len(failed)) / self.fps
            step = (t_next - last_t) / (len(failed) + 1) if t_next > last_t else 1.0 / self.fps
            for why in failed:  # between the good frames on either side
                last_t += step
                yield self._damaged(i, last_t, why)
                i += 1
        # A file that ends well before the frame count its container announces was cut short (a
        # copy or a recording stopped early): said once, as the stream's last status line.  A
        # frame or two of slack, because some containers only estimate the count.
        n = self._length
        if n and n - i > max(1, 0.02 * n):
            yield Frame(i, float(last_t + 1.0 / self.fps), None, f"frame_{i:06d}",
                        f"{self.path.name}: the video ended after {i} of the {n} frames its container announces "
                        "(cut short?)")

    def _msec(self) -> float:
        """The container's time of the frame just read [ms]; 0 (no position) when --fps rules."""
        import cv2

        return 0.0 if self.user_fps else self.cap.get(cv2.CAP_PROP_POS_MSEC)

    def close(self) -> None:
        self.cap.release()


class FrameClock:
    """Seconds since a live stream's first frame.

    The device's own frame times (OpenCV's CAP_PROP_POS_MSEC: the V4L2 buffer time, a stream's
    presentation time) while they are plausible, because a frame that waited in a buffer was
    taken before it was read and the tracker's motion model needs when it was taken; else the
    host's monotonic clock, continuing the same timeline.  Plausible: advancing, and never ahead
    of the host's elapsed time by more than ``slack_s`` plus ``drift`` of it (a backend that
    reports 0 and then an absolute time, or a file served faster than real time, is not a
    camera's clock; a camera's crystal running 50 ppm fast is, and would pass the fixed 1 s after
    5.5 hours).
    """

    def __init__(self, slack_s: float = 1.0, drift: float = 5e-4):
        self.slack_s = slack_s
        self.drift = drift
        self.first_dev = self.first_host = self.last = self.last_host = None
        self.device = True

    def __call__(self, msec: float | None, now: float) -> float:
        """msec: the device's time of this frame [ms] (None: a failed grab); now: host monotonic time [s]."""
        dev = float(msec) / 1000.0 if msec is not None and np.isfinite(msec) else None
        if self.last is None:  # the first grab, good or not, is t = 0
            self.first_dev, self.first_host, self.last, self.last_host = dev, now, 0.0, now
            return 0.0
        if dev is None:  # a failed grab: a host-clock time, not kept (device times resume after it)
            return self.last + max(now - self.last_host, 1e-6)
        if self.device:
            if self.first_dev is None:  # the first grab failed: place the device's origin there
                self.first_dev = dev - (self.last + now - self.last_host)
            t = dev - self.first_dev
            if self.last < t <= (now - self.first_host) * (1.0 + self.drift) + self.slack_s:
                self.last, self.last_host = t, now
                return t
            self.device = False
        t = self.last + max(now - self.last_host, 1e-6)
        self.last, self.last_host = t, now
        return t


class CameraSource(FrameSource):
    """A live stream: a camera index, a ``/dev/video*`` device or a network stream URL (rtsp://...).

    A live camera delivers frames at its own rate whether or not the pipeline keeps up.  With
    ``latest`` (the default) a grabber thread reads continuously and the stream hands out only
    the newest frame, so the pose a robot receives is at most one frame old: the frames the
    pipeline had no time for are dropped, their indices skipped and counted in ``dropped``.
    Without it every frame is delivered in order, and a pipeline slower than the camera works on
    frames that waited in the driver's buffers (for recordings, where nothing may be lost).

    index: the frame's number in the device's stream (so gaps show what was dropped);
    timestamp_s: seconds since the first frame, by :class:`FrameClock` (the driver's frame times
    when plausible, else the host's monotonic clock when the frame left the driver).
    size: (width, height) to ask the device for (the camera file's resolution); ``frame_size``
    is what it agreed to.  A failed grab is a status line, once per run of them;
    ``max_failures`` consecutive ones, or ``stall_s`` seconds without a frame, end the stream
    with another (the camera went away).
    capture: an opened ``cv2.VideoCapture``-like object (read/get/set/release) instead of
    opening ``device``.
    """

    def __init__(self, device: int | str, size: tuple[int, int] | None = None, latest: bool = True,
                 max_failures: int = 30, stall_s: float = 10.0, capture=None):
        import cv2

        if max_failures < 1 or not stall_s > 0:
            raise TrocarposeError(f"camera {device}: max_failures must be >= 1 and stall_s > 0")
        self.spec = str(device)
        self.latest = bool(latest)
        self.max_failures = int(max_failures)
        self.stall_s = float(stall_s)
        self.dropped = 0
        if capture is None:
            capture = _open_capture(device)
        self.cap = capture
        if not self.cap.isOpened():
            raise TrocarposeError(f"{_live_name(device)}: cannot open")
        if size is not None:
            self.cap.set(cv2.CAP_PROP_FRAME_WIDTH, float(size[0]))
            self.cap.set(cv2.CAP_PROP_FRAME_HEIGHT, float(size[1]))
        w, h = (int(self.cap.get(cv2.CAP_PROP_FRAME_WIDTH) or 0), int(self.cap.get(cv2.CAP_PROP_FRAME_HEIGHT) or 0))
        self._size = (w, h) if w > 0 and h > 0 else None
        fps = self.cap.get(cv2.CAP_PROP_FPS)
        self.fps = float(fps) if fps and np.isfinite(fps) and 0 < fps < 1000 else DEFAULT_FPS
        self._thread = None
        self._stop = None
        self._released = False
        self._clock = FrameClock()
        self._depth = BitDepth()

    @property
    def frame_size(self) -> tuple[int, int] | None:
        """(width, height) the device reports it delivers, or None when it does not say."""
        return self._size

    def _grab(self, seq: int) -> Frame:
        import cv2

        ok, img = self.cap.read()
        now, wall = time.monotonic(), time.time()
        msec = self.cap.get(cv2.CAP_PROP_POS_MSEC) if ok and img is not None else None
        t = self._clock(msec, now)
        if not ok or img is None:
            time.sleep(0.05)  # a camera unplugged fails at once: do not spin through max_failures
            return Frame(seq, t, None, f"frame_{seq:06d}", f"camera {self.spec}: grab failed", wall)
        try:
            return Frame(seq, t, to_bgr8(img, self._depth), f"frame_{seq:06d}", None, wall)
        except ValueError as exc:
            return Frame(seq, t, None, f"frame_{seq:06d}", f"camera {self.spec}: {exc}", wall)

    def __iter__(self) -> Iterator[Frame]:
        return self._newest() if self.latest else self._every()

    def _every(self) -> Iterator[Frame]:
        seq, failures = 0, 0
        while failures < self.max_failures:
            fr = self._grab(seq)
            failures = failures + 1 if fr.image is None else 0
            if failures <= 1:  # a run of failed grabs is said once, and once more if it ends the stream
                yield fr
            seq += 1
        yield self._gone(seq, fr.timestamp_s)

    def _gone(self, seq: int, t: float) -> Frame:
        return Frame(seq, t, None, f"frame_{seq:06d}",
                     f"camera {self.spec}: {self.max_failures} grabs failed in a row; stream ended")

    def _newest(self) -> Iterator[Frame]:
        import threading

        slot: dict = {"frame": None, "ended": False}
        cond = threading.Condition()
        self._stop = stop = threading.Event()

        def grabber() -> None:  # the every-frame stream, of which the pipeline takes the newest
            try:
                for fr in self._every():
                    if stop.is_set():
                        break
                    with cond:
                        if slot["frame"] is not None and slot["frame"].image is not None:
                            self.dropped += 1  # overwritten before the pipeline took it
                        slot["frame"] = fr
                        cond.notify()
            finally:
                with cond:
                    slot["ended"] = True
                    cond.notify()

        self._thread = threading.Thread(target=grabber, name=f"grab {self.spec}", daemon=True)
        self._thread.start()
        last = None
        try:
            while True:
                with cond:
                    if not cond.wait_for(lambda: slot["frame"] is not None or slot["ended"], timeout=self.stall_s):
                        i = 0 if last is None else last.index + 1
                        # stamped the stall later than the last frame: timestamps only increase
                        yield Frame(i, 0.0 if last is None else last.timestamp_s + self.stall_s, None, f"frame_{i:06d}",
                                    f"camera {self.spec}: no frame for {self.stall_s:g} s; stream ended")
                        return
                    fr, slot["frame"] = slot["frame"], None
                    ended = slot["ended"]
                if fr is not None:
                    last = fr
                    yield fr
                elif ended:
                    return
        finally:
            stop.set()

    def close(self) -> None:
        if self._released:
            return
        if self._stop is not None:
            self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            if self._thread.is_alive():
                return  # a read still blocks in the driver: releasing under it can crash; exit frees it
        self._released = True
        self.cap.release()


LIVE_URL = re.compile(r"(rtsps?|rtmp|rtp|srt|udp|tcp|https?)://", re.IGNORECASE)


def is_live_spec(spec: str) -> bool:
    """A camera index (``"0"``), a ``/dev/video*`` device or a network stream URL."""
    return bool(re.fullmatch(r"\d+", spec) or spec.startswith("/dev/video") or LIVE_URL.match(spec))


def _live_name(device: int | str) -> str:
    return f"camera {device}" if isinstance(device, int) or str(device).isdigit() else str(device)


def _open_capture(device: int | str):
    """cv2.VideoCapture on a device, without OpenCV's multi-line backend warnings on failure."""
    import os

    import cv2

    # FFmpeg (stream URLs) prints its own lines on a refused connection or a lost packet; the
    # stream's statuses say it once.  Read at FFmpeg's first use; a user's own setting wins.
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
    try:
        return cv2.VideoCapture(int(device) if str(device).isdigit() else str(device))
    finally:
        cv2.utils.logging.setLogLevel(level)


# ---------------------------------------------------------------------------------------------
def split_bag_spec(spec: str) -> tuple[str, str | None]:
    """``"path/to/x.bag:/camera/image_raw"`` -> (path, topic); a spec without a topic -> (spec, None).

    The split is at the first ``":/"`` whose left part exists, so paths with colons still work.
    """
    for m in re.finditer(r":(?=/)", spec):
        left = spec[: m.start()]
        if left and Path(left).exists():
            return left, spec[m.start() + 1 :]
    # A topic typed without its leading slash ("x.bag:camera/image_raw"): ROS names are absolute.
    for m in re.finditer(":", spec):
        left, right = spec[: m.start()], spec[m.start() + 1 :]
        if left and right and Path(left).exists() and is_ros_bag(left):
            return left, "/" + right
    return spec, None


def is_ros_bag(path: str | Path) -> bool:
    """A ROS 1 ``.bag`` file, a ROS 2 bag folder (with metadata.yaml) or a ROS 2 storage file."""
    p = Path(path)
    if p.is_file():
        return p.suffix.lower() in (".bag", ".db3", ".mcap")
    return p.is_dir() and (p / "metadata.yaml").is_file()


def open_source(spec: str, fps: float | None = None, size: tuple[int, int] | None = None,
                latest: bool = True) -> FrameSource:
    """Open a frame source from a command-line spec.

    spec: an image folder; a video file; a live camera (an index such as ``"0"``, a
    ``/dev/video*`` device or a stream URL such as ``rtsp://...``); ``BAG:TOPIC`` for a ROS 1
    ``.bag`` file or a ROS 2 bag folder and an image topic (``BAG`` alone works when the bag has
    exactly one image topic).  fps: frame rate for folders without timestamps.csv (default 30)
    and for videos (it overrides the container's timing).  size, latest: for live cameras, the (width,
    height) to ask for and whether to hand out only the newest frame (see :class:`CameraSource`).
    Raises TrocarposeError naming the spec when it cannot be opened.
    """
    spec = str(spec)
    if not spec.strip():
        raise TrocarposeError("empty source: give an image folder, a video file, a camera index or BAG:TOPIC")
    if is_live_spec(spec) and not (spec.isdigit() and Path(spec).exists()):  # a folder named "0" stays one
        if fps is not None:
            tell(f"{spec}: a live camera is timed by its own clock; --fps {fps:g} is not used")
        return CameraSource(int(spec) if spec.isdigit() else spec, size=size, latest=latest)
    path_str, topic = split_bag_spec(spec)
    path = Path(path_str)
    if topic is not None or is_ros_bag(path):
        from .bags import BagImageSource

        return BagImageSource(path, topic)
    if path.is_dir():
        return ImageFolderSource(path, fps=fps)
    if path.is_file():
        if path.suffix.lower() in IMAGE_SUFFIXES:
            raise TrocarposeError(f"{path}: is a single image; give the folder that holds the frames")
        return VideoSource(path, fps=fps)
    if ":" in spec and not path.exists():
        bag = spec.split(":/", 1)[0] if ":/" in spec else spec.rsplit(":", 1)[0]
        raise TrocarposeError(f"{bag}: bag not found")
    raise TrocarposeError(f"{spec}: no such file or folder")


def open_camera_source(spec, camera, fps: float | None = None, latest: bool = True) -> FrameSource:
    """:func:`open_source` for a calibrated ``camera``: a live camera is asked for the size its
    intrinsics belong to, and a video or camera whose frames are another size is refused now, in
    one line naming both sizes, rather than on every frame."""
    source = open_source(str(spec), fps=fps, size=(camera.width, camera.height), latest=latest)
    size = getattr(source, "frame_size", None)
    if size is not None and tuple(size) != (camera.width, camera.height):
        source.close()
        from .bags import BagImageSource

        what = ("video frames are" if isinstance(source, VideoSource) else
                "the topic's images are" if isinstance(source, BagImageSource) else "the camera delivers")
        hint = " (it did not accept that size)" if isinstance(source, CameraSource) else ""
        raise TrocarposeError(f"{spec}: {what} {size[0]}x{size[1]} but the camera file was calibrated "
                              f"for {camera.width}x{camera.height}{hint}")
    return source
