"""Reading one image file with a reason when it cannot be used.

``cv2.imdecode`` returns a half-grey picture for a JPEG cut short, and a picture whose lower part
is garbage for a JPEG damaged in the middle: libjpeg only prints "Premature end of JPEG file" or
"Corrupt JPEG data: ..." on the process's stderr, naming no file.  A truncated upload, a
half-copied frame or a bit error would so silently give fewer or wrong trocars.  The decoder's
messages are therefore read back (:func:`decode_image_bytes`) and such a file is refused.  A PNG
must end with its IEND chunk (PNG spec 5.6).  ``cv2.imread`` also returns only the first frame of
an animated GIF, PNG or WebP or a multi-page TIFF, so such a file is refused, not cut to one frame.
"""

from __future__ import annotations

import os
import re
import sys
import threading
from pathlib import Path

import numpy as np

from ..errors import TrocarposeError

_JPEG_SOI = b"\xff\xd8"
_PNG_SIG = b"\x89PNG\r\n\x1a\n"


def shown_name(name: str | os.PathLike) -> str:
    """A file name as valid Unicode text for JSON, CSV and messages: bytes of a name that is not
    valid UTF-8 (lone surrogates in Python, which strict JSON readers refuse) are written as
    ``\\xNN``, so ``caf\\xe9.jpg`` still tells which file it was."""
    s = os.fspath(name)
    s = s if isinstance(s, str) else os.fsdecode(s)
    try:
        return s.encode("utf-8", errors="surrogateescape").decode("utf-8", errors="backslashreplace")
    except UnicodeEncodeError:  # a surrogate no file name decoded to (e.g. a JSON "\\ud800"): escaped as such
        return s.encode("utf-8", errors="backslashreplace").decode("utf-8")


def opencv_path(path: str | os.PathLike) -> str:
    """``str(path)`` for a path handed to OpenCV (imwrite, VideoCapture, VideoWriter, FileStorage),
    or a one-line :class:`TrocarposeError` when the name is not valid UTF-8 (Latin-1 names from an
    old share or a FAT stick arrive as lone surrogates): OpenCV's binding crashes the process on
    those (SIGSEGV, no message), which is worse than refusing them."""
    s = os.fspath(path)
    s = s if isinstance(s, str) else os.fsdecode(s)
    try:
        s.encode("utf-8")
    except UnicodeEncodeError:
        from ..errors import TrocarposeError

        raise TrocarposeError(f"{shown_name(s)}: the file name is not valid UTF-8, which OpenCV cannot open; "
                              "rename it") from None
    return s


def encoding_problem(data: bytes) -> str | None:
    """Why the encoded bytes of an image file are unusable, or None if nothing is wrong with them.

    Checks emptiness and a missing PNG end chunk (trailing zero padding is allowed); a JPEG's
    damage is told by its decoder (:func:`decode_image_bytes`), other formats are left to theirs."""
    if not data:
        return "empty file"
    tail = data[-64:].rstrip(b"\x00")
    if data[:8] == _PNG_SIG and b"IEND" not in tail[-12:]:
        return "truncated PNG (no IEND chunk)"
    return None


# libjpeg's warnings that mean pixels were made up (jerror.h: JWRN_JPEG_EOF, JWRN_EXTRANEOUS_DATA,
# JWRN_HIT_MARKER, JWRN_MUST_RESYNC, JWRN_NOT_SEQUENTIAL); other messages (an unknown APP marker,
# a libpng iCCP note) leave the pixels as they are.
_JPEG_DAMAGE = {"Premature end of JPEG file": "truncated JPEG", "Corrupt JPEG data": "corrupt JPEG data"}
_FD2_LOCK = threading.Lock()


def _decoder_messages(decode):
    """Run ``decode()`` with file descriptor 2 sent into a pipe; (its result, the text the C
    libraries wrote there).  OpenCV's codecs print their warnings and errors straight to fd 2,
    where Python's ``sys.stderr`` cannot see them.  A pipe needs no temporary directory, and its
    write end does not block: a text beyond its 64 KiB is dropped, not waited on.  With fd 2 closed
    (a daemon started with ``2>&-``) it is opened for the call and closed again, so the check still
    runs.  A lock keeps two threads from swapping fd 2 at once; what another thread writes
    meanwhile (a progress bar) is passed on by the caller (:func:`decode_image_bytes`), and a
    C library's message from another thread's own decode cannot be told from this one's."""
    with _FD2_LOCK:
        try:
            sys.stderr.flush()
        except (OSError, ValueError, AttributeError):
            pass
        closed = False
        try:
            os.fstat(2)
        except OSError:
            closed = True
            fd = os.open(os.devnull, os.O_WRONLY)  # takes fd 2, the lowest free one
            if fd != 2:
                os.dup2(fd, 2)
                os.close(fd)
        try:
            r, w = os.pipe()
            saved = os.dup(2)
        except OSError:  # out of descriptors: decode unchecked rather than not at all
            if closed:
                os.close(2)
            return decode(), ""
        chunks = []
        try:
            os.set_blocking(w, False)
            os.dup2(w, 2)
            try:
                result = decode()
            finally:
                os.dup2(saved, 2)
                os.close(saved)
                os.close(w)
                if closed:
                    os.close(2)
            while True:
                b = os.read(r, 65536)
                if not b:
                    break
                chunks.append(b)
        finally:
            os.close(r)
    return result, b"".join(chunks).decode("utf-8", errors="replace")


def _is_padding(data: bytes, line: str) -> bool:
    """Whether libjpeg's "N extraneous bytes before marker 0xd9" are N copies of one byte just
    before the end marker: an encoder's or a copy tool's padding of a complete image (it decodes to
    the same pixels), not the unread tail of a scan that lost its way."""
    m = re.search(r"(\d+) extraneous bytes before marker 0xd9", line)
    end = data.rfind(b"\xff\xd9")
    if not m or end < 0:
        return False
    n = int(m.group(1))
    tail = data[max(0, end - n):end]
    return len(tail) == n and len(set(tail)) == 1


def decode_image_bytes(data: bytes, flags: int) -> tuple[np.ndarray | None, str | None]:
    """(image, None) or (None, reason) for the encoded bytes of one image (any format OpenCV reads).

    A JPEG whose decoder reports made-up pixels (a truncated file, damaged entropy-coded data) is
    refused with libjpeg's own words: "truncated JPEG (Premature end of JPEG file)", "corrupt JPEG
    data (libjpeg: 30 extraneous bytes before marker 0xd9)".  libjpeg does not notice every damage:
    of 51 runs of 64 equal bytes written over a photo's data, 29 were reported (all 17 runs of 0xFF,
    12 of the 34 others); the rest decode to wrong pixels without a word, and no reader can tell.  Bytes after a JPEG's end marker (a
    phone's "motion photo" with its video appended) are fine.  Other decoder output is dropped
    when the image decodes and quoted in the reason when it does not."""
    import cv2

    problem = encoding_problem(data)
    if problem:
        return None, problem

    def decode():
        try:
            return cv2.imdecode(np.frombuffer(data, np.uint8), flags)
        except cv2.error:
            return None

    img, text = _decoder_messages(decode)
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    if data[:2] == _JPEG_SOI:
        for ln in lines:
            for start, what in _JPEG_DAMAGE.items():
                if ln.startswith(start) and not _is_padding(data, ln):
                    detail = ln if start == "Premature end of JPEG file" else f"libjpeg: {ln.split(':', 1)[-1].strip()}"
                    return None, f"{what} ({detail})"
    if img is None and data[:2] == _JPEG_SOI and b"\xff\xd9" not in data[2:]:
        return None, "truncated JPEG (no end-of-image marker)"  # cut inside its headers: no message
    if img is None:
        said = next((ln for ln in lines if "error" in ln.lower()), lines[0] if lines else "")
        return None, "corrupt or not an image" + (f" ({said[:120]})" if said else "")
    if text:  # a codec's harmless note, or another thread's output (a progress bar): as before
        try:
            os.write(2, text.encode("utf-8", errors="replace"))
        except OSError:
            pass
    return img, None


def _may_hold_frames(data: bytes) -> bool:
    """Whether the encoded bytes are of a format that can hold several frames (GIF, TIFF, APNG, WebP)."""
    return (data[:4] in (b"GIF8", b"II*\x00", b"MM\x00*")
            or (data[:8] == _PNG_SIG and b"acTL" in data[:4096])
            or (data[:4] == b"RIFF" and data[8:12] == b"WEBP" and b"ANIM" in data[:64]))


def read_image_file(path: str | Path, flags: int | None = None) -> tuple[np.ndarray | None, str | None]:
    """(image, None) or (None, reason) for an image file; flags: cv2.IMREAD_* (default: BGR, EXIF orientation ignored).

    reason is one line: "image not found", "broken symbolic link (to ...)", "is a folder", "empty file", "truncated JPEG ...",
    "N frames in one file ...", "corrupt or not an image"."""
    import cv2

    path = Path(path)
    if not path.exists():
        if path.is_symlink():  # a moved or unmounted target: say so, the name itself is there
            return None, f"broken symbolic link (to {shown_name(os.readlink(path))})"
        return None, "image not found"
    if path.is_dir():
        return None, "is a folder, expected an image"
    try:
        data = path.read_bytes()
    except OSError as exc:
        return None, f"cannot read ({exc.strerror or exc})"
    # EXIF orientation is ignored: the intrinsics describe the sensor's pixel grid, and video
    # frames and IMREAD_UNCHANGED reads (track's frames) never rotate.
    default = cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION
    img, problem = decode_image_bytes(data, default if flags is None else flags)
    if img is None:
        return None, problem
    if _may_hold_frames(data):
        try:
            try:
                n = cv2.imcount(opencv_path(path))
            except TrocarposeError:  # cv2.imcount crashes on a name that is not UTF-8: count from the bytes
                ok, pages = cv2.imdecodemulti(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
                n = len(pages) if ok else 1
        except cv2.error:
            n = 1
        if n > 1:
            return None, (f"{n} frames in one file (animated or multi-page); give one image per file, "
                          "or `trocarpose track` a video")
    return img, None


def read_image_or_raise(path: str | Path, what: str = "image", flags: int | None = None) -> np.ndarray:
    """:func:`read_image_file`, with a one-line :class:`TrocarposeError` naming the file and the reason
    ("<path>: cannot read <what> (truncated JPEG ...)") instead of (None, reason)."""
    from ..errors import TrocarposeError

    img, reason = read_image_file(path, flags)
    if img is None:
        raise TrocarposeError(f"{path}: {what} not found" if reason == "image not found" else
                              f"{path}: cannot read {what} ({reason})")
    return img


def file_encoding_problem(path: str | Path) -> str | None:
    """:func:`encoding_problem` of a file from its first and last bytes only (the markers it checks
    sit there), so that a folder of large photos can be checked without reading them whole; a JPEG
    must also end with its end-of-image marker (FF D9, ITU-T T.81 B.2.1) here, since it is not
    decoded: a cut photo is found before a worker stops on it."""
    path = Path(path)
    with open(path, "rb") as f:
        head = f.read(8)
        size = f.seek(0, 2)
        f.seek(max(size - 64, len(head)))
        tail = f.read()
    if head[:2] == _JPEG_SOI and not tail.rstrip(b"\x00").endswith(b"\xff\xd9"):
        return "truncated JPEG (no end-of-image marker)"
    return encoding_problem(head + tail) if size > len(head) else encoding_problem(head)


def exif_orientation(path: str | Path) -> int:
    """The EXIF Orientation tag (1-8) of an image file; 1 (as stored) when it has none or it
    cannot be read.  Phones store a portrait photo in the sensor's landscape grid with tag 6,
    and every viewer shows it turned."""
    try:
        from PIL import Image
    except ImportError:  # Pillow comes with matplotlib; without it nothing can be said
        return 1
    try:
        with Image.open(path) as im:
            o = int(im.getexif().get(0x0112, 1))
    except Exception:  # any unreadable header: the pixel reader reports the file's problems
        return 1
    return o if 1 <= o <= 8 else 1


def exif_display_to_stored(uv: np.ndarray, orientation: int, width: int, height: int) -> np.ndarray:
    """Pixel coordinates (N, 2) taken on an image as a viewer shows it (turned by its EXIF
    ``orientation``) -> the same points in the stored ``width`` x ``height`` grid.

    The eight orientations (EXIF 2.32, tag 0x0112; as applied by ``cv2.imread`` without
    IMREAD_IGNORE_ORIENTATION): 1 as stored, 2 mirrored left-right, 3 turned 180°, 4 mirrored
    top-bottom, 5 transposed, 6 turned 90° clockwise, 7 transversed, 8 turned 90° anticlockwise.
    Pixel centres are integers, so a mirror maps u to (width - 1) - u."""
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    x, y = uv[:, 0], uv[:, 1]
    W, H = float(width - 1), float(height - 1)
    stored = {
        1: (x, y), 2: (W - x, y), 3: (W - x, H - y), 4: (x, H - y),
        5: (y, x), 6: (y, H - x), 7: (W - y, H - x), 8: (W - y, x),
    }[int(orientation)]
    return np.stack(stored, axis=1)
