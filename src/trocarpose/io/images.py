"""Reading one image file with a reason when it cannot be used.

``cv2.imread`` returns a half-grey picture for a JPEG cut short (it only prints libjpeg's
"Premature end of JPEG file"), so a truncated upload or a half-copied frame would silently give
fewer trocars.  The end markers are checked first: JPEG must end with EOI (FF D9, ITU-T T.81
B.2.1), PNG with its IEND chunk (PNG spec 5.6).  ``cv2.imread`` also returns only the first frame
of an animated GIF, PNG or WebP or a multi-page TIFF, so such a file is refused, not cut to one frame.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

_JPEG_SOI = b"\xff\xd8"
_PNG_SIG = b"\x89PNG\r\n\x1a\n"


def encoding_problem(data: bytes) -> str | None:
    """Why the encoded bytes of an image file are unusable, or None if nothing is wrong with them.

    Checks emptiness and a missing JPEG/PNG end marker (trailing zero padding is allowed);
    other formats are left to the decoder."""
    if not data:
        return "empty file"
    tail = data[-64:].rstrip(b"\x00")
    if data[:2] == _JPEG_SOI and not tail.endswith(b"\xff\xd9"):
        return "truncated JPEG (no end-of-image marker)"
    if data[:8] == _PNG_SIG and b"IEND" not in tail[-12:]:
        return "truncated PNG (no IEND chunk)"
    return None


def _may_hold_frames(data: bytes) -> bool:
    """Whether the encoded bytes are of a format that can hold several frames (GIF, TIFF, APNG, WebP)."""
    return (data[:4] in (b"GIF8", b"II*\x00", b"MM\x00*")
            or (data[:8] == _PNG_SIG and b"acTL" in data[:4096])
            or (data[:4] == b"RIFF" and data[8:12] == b"WEBP" and b"ANIM" in data[:64]))


def read_image_file(path: str | Path, flags: int | None = None) -> tuple[np.ndarray | None, str | None]:
    """(image, None) or (None, reason) for an image file; flags: cv2.IMREAD_* (default: BGR, EXIF orientation ignored).

    reason is one line: "image not found", "is a folder", "empty file", "truncated JPEG ...",
    "N frames in one file ...", "corrupt or not an image"."""
    import cv2

    path = Path(path)
    if not path.exists():
        return None, "image not found"
    if path.is_dir():
        return None, "is a folder, expected an image"
    try:
        data = path.read_bytes()
    except OSError as exc:
        return None, f"cannot read ({exc.strerror or exc})"
    problem = encoding_problem(data)
    if problem:
        return None, problem
    # EXIF orientation is ignored: the intrinsics describe the sensor's pixel grid, and video
    # frames and IMREAD_UNCHANGED reads (track's frames) never rotate.
    default = cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION
    try:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), default if flags is None else flags)
    except cv2.error:
        img = None
    if img is None:
        return None, "corrupt or not an image"
    if _may_hold_frames(data):
        try:
            n = cv2.imcount(str(path))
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
    sit there), so that a folder of large photos can be checked without reading them whole."""
    path = Path(path)
    with open(path, "rb") as f:
        head = f.read(8)
        size = f.seek(0, 2)
        f.seek(max(size - 64, len(head)))
        tail = f.read()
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
