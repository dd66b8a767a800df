"""Calibration boards: SPEC strings, OpenCV board objects, detection and exact board images.

SPEC grammar (case-insensitive, fields separated by ``:``)::

    checkerboard:COLSxROWS:SQUARE_MM                 COLSxROWS inner corners
    charuco:COLSxROWS:SQUARE_MM:MARKER_MM:DICT[:legacy]
                                                     COLSxROWS squares; ``legacy`` = the pre-4.6
                                                     OpenCV pattern (even row counts differ)
    aruco-grid:COLSxROWS:DICT:MARKER_MM:GAP_MM[:skip=...][:first=ID]
                                                     COLSxROWS markers (cv2.aruco.GridBoard)
    colibri5                                         the public dataset's board:
                                                     aruco-grid:8x8:DICT_7X7_1000:9.62:2.03:skip=center

``skip=`` lists markers that are not printed: ids and ranges (``18-21,26``), ``center`` (the centre
block of cols//2 x rows//2 markers) or ``centerWxH``.  Unprinted markers need not be listed —
detection simply does not find them and every step works with any subset — but listing them keeps
``refineDetectedMarkers`` from searching for them and lets :func:`board_image` print the real board.

Board frame (OpenCV's, for every kind): origin at the outer (top-left) corner of marker 0 — for a
checkerboard, at the first inner corner; for ChArUco, at the board's outer corner — x along the
first row, y down the columns, z = x × y pointing into the board (away from a viewer of its face).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import cv2
import numpy as np

from ..errors import TrocarposeError

PRESETS = {
    "colibri5": "aruco-grid:8x8:DICT_7X7_1000:9.62:2.03:skip=center",
}

_KINDS = ("checkerboard", "charuco", "aruco-grid")
# Undecoded marker-like squares in an image where no marker decodes, from which a miss is
# reported as a likely wrong dictionary rather than "not found"
MISS_DICTIONARY_SQUARES = 8


def _dictionary_id(name: str, spec: str) -> int:
    key = name.strip().upper()
    if not key.startswith("DICT_"):
        key = "DICT_" + key
    value = getattr(cv2.aruco, key, None)
    if not isinstance(value, int):
        known = sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_") and n.upper() == n)
        raise TrocarposeError(
            f"board '{spec}': unknown ArUco dictionary '{name}' (known: {', '.join(known)})"
        )
    return value


def _size(text: str, spec: str, what: str) -> tuple[int, int]:
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not m:
        raise TrocarposeError(f"board '{spec}': {what} must look like COLSxROWS (e.g. 8x8), got '{text}'")
    cols, rows = int(m.group(1)), int(m.group(2))
    if cols < 1 or rows < 1:
        raise TrocarposeError(f"board '{spec}': {what} must be at least 1x1, got '{text}'")
    return cols, rows


def _mm(text: str, spec: str, what: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise TrocarposeError(f"board '{spec}': {what} must be a number of millimetres, got '{text}'") from None
    if not np.isfinite(v) or v <= 0:
        raise TrocarposeError(f"board '{spec}': {what} must be a positive number of millimetres, got '{text}'")
    if v > 10_000.0:  # a printed board; metres or a typo would overflow OpenCV's pose maths
        raise TrocarposeError(f"board '{spec}': {what} of {text} mm is not a printed board's (at most 10 m)")
    if v < 0.1:  # no printer makes a marker this small: sizes given in metres (0.00962 for 9.62 mm)
        raise TrocarposeError(f"board '{spec}': {what} of {text} mm is not a printed board's (at least 0.1 mm): "
                              "sizes are in millimetres, not metres")
    return v


def _skip_ids(text: str, cols: int, rows: int, first: int, spec: str) -> tuple[int, ...]:
    out: set[int] = set()
    for tok in (t.strip().lower() for t in text.split(",")):
        if not tok:
            continue
        m = re.fullmatch(r"cent(?:er|re)(?:(\d+)x(\d+))?", tok)
        if m:
            w = int(m.group(1)) if m.group(1) else cols // 2
            h = int(m.group(2)) if m.group(2) else rows // 2
            if w > cols or h > rows or w < 1 or h < 1:
                raise TrocarposeError(f"board '{spec}': skip block {w}x{h} does not fit a {cols}x{rows} grid")
            c0, r0 = (cols - w) // 2, (rows - h) // 2
            out.update(first + r * cols + c for r in range(r0, r0 + h) for c in range(c0, c0 + w))
            continue
        m = re.fullmatch(r"(\d+)(?:-(\d+))?", tok)
        if not m:
            raise TrocarposeError(
                f"board '{spec}': skip= takes marker ids, ranges (18-21) or 'center', got '{tok}'"
            )
        a = int(m.group(1))
        b = int(m.group(2)) if m.group(2) else a
        if b < a:
            raise TrocarposeError(f"board '{spec}': empty skip range '{tok}'")
        out.update(range(a, b + 1))
    bad = sorted(i for i in out if not first <= i < first + cols * rows)
    if bad:
        raise TrocarposeError(f"board '{spec}': skip ids {bad} are not on the board (ids {first}..{first + cols * rows - 1})")
    if len(out) >= cols * rows:
        raise TrocarposeError(f"board '{spec}': skip= removes every marker")
    return tuple(sorted(out))


@dataclass
class BoardObservation:
    """A board found in one image.

    obj_points: (N,3) board-frame points [mm]; img_points: (N,2) their pixels;
    groups: (N,) which marker (ArUco id) or corner (ChArUco/checkerboard id) each point belongs to,
    used to reject a whole misdetected marker at once; n_markers: markers found (corners for a
    checkerboard); marker_corners / marker_ids: the raw ArUco detections (for drawing).
    """

    obj_points: np.ndarray
    img_points: np.ndarray
    groups: np.ndarray
    n_markers: int
    marker_corners: list = field(default_factory=list)
    marker_ids: np.ndarray | None = None
    duplicate_ids: list = field(default_factory=list)  # board ids seen more than once: left out

    @property
    def n_points(self) -> int:
        return int(len(self.obj_points))


@dataclass
class BoardSpec:
    """A parsed board SPEC (see the module docstring). Lengths in mm."""

    kind: str
    cols: int
    rows: int
    text: str
    square_mm: float = 0.0
    marker_mm: float = 0.0
    gap_mm: float = 0.0
    dictionary: str = ""
    skip: tuple[int, ...] = ()
    first_id: int = 0
    legacy: bool = False
    _board: object = field(default=None, repr=False, compare=False)

    # -- construction ------------------------------------------------------------------------
    @classmethod
    def parse(cls, spec: str) -> "BoardSpec":
        """Parse a SPEC string; a malformed one raises a one-line TrocarposeError."""
        if not isinstance(spec, str) or not spec.strip():
            raise TrocarposeError("board: empty SPEC (e.g. aruco-grid:8x8:DICT_7X7_1000:9.62:2.03)")
        text = spec.strip()
        text = PRESETS.get(text.lower(), text)
        parts = [p.strip() for p in text.split(":")]
        kind = parts[0].lower()
        if kind not in _KINDS:
            raise TrocarposeError(
                f"board '{spec}': unknown kind '{parts[0]}' (expected {', '.join(_KINDS)} or a preset: "
                f"{', '.join(PRESETS)})"
            )
        if kind == "checkerboard":
            if len(parts) != 3:
                raise TrocarposeError(f"board '{spec}': expected checkerboard:COLSxROWS:SQUARE_MM")
            cols, rows = _size(parts[1], spec, "inner corners")
            if cols < 2 or rows < 2:
                raise TrocarposeError(f"board '{spec}': a checkerboard needs at least 2x2 inner corners")
            return cls("checkerboard", cols, rows, text, square_mm=_mm(parts[2], spec, "square size"))
        if kind == "charuco":
            if len(parts) not in (5, 6) or (len(parts) == 6 and parts[5].lower() != "legacy"):
                raise TrocarposeError(
                    f"board '{spec}': expected charuco:COLSxROWS:SQUARE_MM:MARKER_MM:DICT[:legacy]"
                )
            cols, rows = _size(parts[1], spec, "squares")
            if cols < 2 or rows < 2:
                raise TrocarposeError(f"board '{spec}': a ChArUco board needs at least 2x2 squares")
            sq, mk = _mm(parts[2], spec, "square size"), _mm(parts[3], spec, "marker size")
            if mk >= sq:
                raise TrocarposeError(f"board '{spec}': the marker ({mk} mm) must be smaller than the square ({sq} mm)")
            _dictionary_id(parts[4], spec)
            board = cls("charuco", cols, rows, text, square_mm=sq, marker_mm=mk, dictionary=parts[4].upper(),
                        legacy=len(parts) == 6)
            n_markers, n_dict = cols * rows // 2, board.dictionary_obj().bytesList.shape[0]
            if n_markers > n_dict:  # half the squares hold a marker
                raise TrocarposeError(f"board '{spec}': {n_markers} markers do not fit {board.dictionary} ({n_dict} ids)")
            return board
        # aruco-grid
        if len(parts) < 5:
            raise TrocarposeError(f"board '{spec}': expected aruco-grid:COLSxROWS:DICT:MARKER_MM:GAP_MM[:skip=IDS]")
        cols, rows = _size(parts[1], spec, "markers")
        _dictionary_id(parts[2], spec)
        mk, gap = _mm(parts[3], spec, "marker size"), _mm(parts[4], spec, "gap")
        options = {}
        for opt in parts[5:]:
            key, eq, value = opt.partition("=")
            key = key.strip().lower()
            if not eq or key not in ("skip", "first") or key in options:
                raise TrocarposeError(f"board '{spec}': unknown or repeated option '{opt}' (expected skip=IDS, first=ID)")
            options[key] = value.strip()
        first = 0
        if "first" in options:
            if not options["first"].isdigit():
                raise TrocarposeError(f"board '{spec}': first= must be a marker id, got '{options['first']}'")
            first = int(options["first"])
        board = cls("aruco-grid", cols, rows, text, marker_mm=mk, gap_mm=gap, dictionary=parts[2].upper(),
                    first_id=first)
        n_dict = board.dictionary_obj().bytesList.shape[0]
        if first + cols * rows > n_dict:
            raise TrocarposeError(
                f"board '{spec}': {cols * rows} markers from id {first} do not fit {board.dictionary} ({n_dict} ids)"
            )
        if "skip" in options:
            board.skip = _skip_ids(options["skip"], cols, rows, first, spec)
        return board

    # -- OpenCV objects ----------------------------------------------------------------------
    def dictionary_obj(self):
        return cv2.aruco.getPredefinedDictionary(_dictionary_id(self.dictionary, self.text))

    @property
    def orientation_unique(self) -> bool:
        """False for a checkerboard: its corner order, hence its frame, can flip by 180° between views."""
        return self.kind != "checkerboard"

    @property
    def board(self):
        """The cv2.aruco board (GridBoard, a generic Board without the skipped markers, or
        CharucoBoard); None for a checkerboard."""
        if self._board is None and self.kind != "checkerboard":
            d = self.dictionary_obj()
            if self.kind == "charuco":
                b = cv2.aruco.CharucoBoard((self.cols, self.rows), self.square_mm, self.marker_mm, d)
                if self.legacy:
                    b.setLegacyPattern(True)
            else:
                ids = np.arange(self.first_id, self.first_id + self.cols * self.rows, dtype=np.int32)
                b = cv2.aruco.GridBoard((self.cols, self.rows), self.marker_mm, self.gap_mm, d, ids)
                if self.skip:
                    keep = [i for i, m in enumerate(ids) if int(m) not in set(self.skip)]
                    obj = [np.asarray(b.getObjPoints()[i], dtype=np.float32) for i in keep]
                    b = cv2.aruco.Board(obj, d, ids[keep].reshape(-1, 1))
            self._board = b
        return self._board

    def object_points(self) -> np.ndarray:
        """All of the board's feature points (N,3) [mm] in the board frame."""
        if self.kind == "checkerboard":
            g = np.mgrid[0 : self.cols, 0 : self.rows].T.reshape(-1, 2) * self.square_mm
            return np.column_stack([g, np.zeros(len(g))])
        if self.kind == "charuco":
            return np.asarray(self.board.getChessboardCorners(), dtype=float).reshape(-1, 3)
        return np.concatenate([np.asarray(o, dtype=float).reshape(4, 3) for o in self.board.getObjPoints()])

    def extent_mm(self) -> tuple[float, float, float, float]:
        """(x_min, y_min, x_max, y_max) of the printed pattern in the board frame [mm]."""
        if self.kind == "checkerboard":
            s = self.square_mm
            return -s, -s, self.cols * s, self.rows * s
        if self.kind == "charuco":
            return 0.0, 0.0, self.cols * self.square_mm, self.rows * self.square_mm
        w = self.cols * self.marker_mm + (self.cols - 1) * self.gap_mm
        h = self.rows * self.marker_mm + (self.rows - 1) * self.gap_mm
        return 0.0, 0.0, w, h

    @property
    def n_markers_total(self) -> int:
        if self.kind == "checkerboard":
            return self.cols * self.rows
        return len(self.board.getIds())

    # -- detection ---------------------------------------------------------------------------
    def _detector_params(self):
        p = cv2.aruco.DetectorParameters()
        # Sub-pixel corners: the board pose and calibration depend on them.  OpenCV's stopping
        # accuracy (0.1 px) is kept: a tighter 0.01 let the iterations wander on 40-50 px markers
        # of rendered board views (corner error 0.56 -> 0.72 px RMS against the rendered truth).
        p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        p.cornerRefinementMaxIterations = 50
        return p

    def detect(self, image: np.ndarray, K: np.ndarray | None = None, dist: np.ndarray | None = None) -> BoardObservation | None:
        """Find the board in an image (BGR or gray); None when it is not found.

        K, dist (optional): lets ``refineDetectedMarkers`` / ChArUco interpolation use the camera.
        """
        self.last_miss = None  # why the last image gave no observation, when more is known than "not found"
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        if gray.dtype != np.uint8:
            raise TrocarposeError(f"board detection needs 8-bit images, got {gray.dtype}")
        if self.kind == "checkerboard":
            return self._detect_checkerboard(gray)
        if self.kind == "charuco":
            return self._detect_charuco(gray, K, dist)
        return self._detect_grid(gray, K, dist)

    def _detect_grid(self, gray, K, dist):
        board = self.board
        det = cv2.aruco.ArucoDetector(self.dictionary_obj(), self._detector_params(), cv2.aruco.RefineParameters())
        corners, ids, rejected = det.detectMarkers(gray)
        if ids is None or len(ids) == 0:
            if len(rejected) >= MISS_DICTIONARY_SQUARES:
                # a board's worth of marker-like squares that none decode: most often a print of
                # another dictionary (a 6x6 board read as 7x7 finds no marker at all)
                self.last_miss = (f"no {self.dictionary} marker decoded, though {len(rejected)} marker-like squares "
                                  "were found: blurred, or another dictionary than the SPEC's?")
            return None
        if K is not None:
            corners, ids, rejected, _ = det.refineDetectedMarkers(
                gray, board, corners, ids, rejected, np.asarray(K, float), None if dist is None else np.asarray(dist, float)
            )
        else:
            corners, ids, rejected, _ = det.refineDetectedMarkers(gray, board, corners, ids, rejected)
        board_ids = set(int(i) for i in np.asarray(board.getIds()).ravel())
        keep = [k for k, i in enumerate(np.asarray(ids).ravel()) if int(i) in board_ids]
        if not keep:
            seen = sorted(set(int(i) for i in np.asarray(ids).ravel()))
            self.last_miss = (f"{len(seen)} {self.dictionary} marker(s) seen (ids {', '.join(map(str, seen[:8]))}"
                              f"{' ...' if len(seen) > 8 else ''}), none of the board's ids "
                              f"{min(board_ids)}-{max(board_ids)}: is the board SPEC right?")
            return None
        # An id seen twice (a second print of the board, or another target with the same
        # dictionary in view) cannot say which copy is this board's: one PnP over both gave a
        # pose 100 mm off at 292 px RMS.  Every copy of such an id is left out.
        flat = np.asarray(ids).ravel()
        uniq, count = np.unique(flat[keep], return_counts=True)
        dup = sorted(int(i) for i in uniq[count > 1])
        keep = [k for k in keep if int(flat[k]) not in dup]
        if not keep:
            self.last_miss = (f"every board marker found is seen more than once (ids {', '.join(map(str, dup[:8]))}"
                              f"{' ...' if len(dup) > 8 else ''}): two boards, or a second print, in view?")
            return None
        corners = [corners[k] for k in keep]
        ids = flat[keep].reshape(-1, 1).astype(np.int32)
        obj, img = board.matchImagePoints(corners, ids)
        obj = np.asarray(obj, dtype=float).reshape(-1, 3)
        img = np.asarray(img, dtype=float).reshape(-1, 2)
        # matchImagePoints emits 4 corners per matched marker, in detection order.
        groups = np.repeat(ids.ravel(), 4)
        if len(groups) != len(obj):
            raise RuntimeError("matchImagePoints returned an unexpected number of points")
        return BoardObservation(obj, img, groups, len(ids), list(corners), ids, dup)

    def _detect_charuco(self, gray, K, dist):
        cp = cv2.aruco.CharucoParameters()
        if K is not None:
            cp.cameraMatrix = np.asarray(K, float)
            cp.distCoeffs = np.zeros(5) if dist is None else np.asarray(dist, float)
        cp.tryRefineMarkers = True
        det = cv2.aruco.CharucoDetector(self.board, cp, self._detector_params(), cv2.aruco.RefineParameters())
        ch_corners, ch_ids, m_corners, m_ids = det.detectBoard(gray)
        n_markers = 0 if m_ids is None else len(m_ids)
        if ch_ids is None or len(ch_ids) < 4:
            return None
        obj, img = self.board.matchImagePoints(ch_corners, ch_ids)
        obj = np.asarray(obj, dtype=float).reshape(-1, 3)
        img = np.asarray(img, dtype=float).reshape(-1, 2)
        return BoardObservation(obj, img, np.asarray(ch_ids).ravel().astype(int), n_markers,
                                list(m_corners) if m_corners is not None else [], m_ids)

    def _detect_checkerboard(self, gray):
        size = (self.cols, self.rows)
        flags = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_ACCURACY
        found, corners = cv2.findChessboardCornersSB(gray, size, flags=flags)
        if not found:
            found, corners = cv2.findChessboardCorners(
                gray, size, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
            )
            if not found:
                return None
            corners = cv2.cornerSubPix(
                gray, corners, (5, 5), (-1, -1), (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 0.01)
            )
        img = np.asarray(corners, dtype=float).reshape(-1, 2)
        obj = self.object_points()
        return BoardObservation(obj, img, np.arange(len(obj)), len(obj))


def parse_board(spec: str) -> BoardSpec:
    """Parse a board SPEC string (see :mod:`trocarpose.annotate.board`)."""
    return BoardSpec.parse(spec)


def board_image(spec: BoardSpec, px_per_mm: float, margin_mm: float | None = None,
                supersample: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Draw the board exactly as printed (8-bit gray) and give its pixel -> board-frame mapping.

    px_per_mm: resolution; margin_mm: white border around the pattern (default half a marker or
    square); supersample: anti-aliasing factor. Returns (image (H,W) uint8, A (3,3)) where
    A @ [u, v, 1] = [X, Y, 1] maps a pixel centre to board-frame millimetres.  Unlike
    ``GridBoard.generateImage`` the marker edges land at their exact sub-pixel positions for any
    resolution, which is what a synthetic test with a known homography needs.
    """
    if px_per_mm <= 0 or supersample < 1:
        raise TrocarposeError(f"board_image: px_per_mm and supersample must be positive, got {px_per_mm}, {supersample}")
    if margin_mm is None:
        margin_mm = 0.5 * (spec.square_mm if spec.kind != "aruco-grid" else spec.marker_mm)
    x0, y0, x1, y1 = spec.extent_mm()
    x0, y0, x1, y1 = x0 - margin_mm, y0 - margin_mm, x1 + margin_mm, y1 + margin_mm
    W = int(np.ceil((x1 - x0) * px_per_mm))
    H = int(np.ceil((y1 - y0) * px_per_mm))
    s = px_per_mm * supersample
    # Board-frame coordinates of the supersampled pixel centres.
    X = (np.arange(W * supersample) + 0.5) / s + x0
    Y = (np.arange(H * supersample) + 0.5) / s + y0
    img = np.full((H * supersample, W * supersample), 255, np.uint8)

    def paint_cells(cx0, cy0, size, cells):
        """Paint a square of size [mm] at (cx0, cy0) whose n x n cells take the values ``cells``."""
        n = cells.shape[0]
        ui = np.nonzero((X >= cx0) & (X < cx0 + size))[0]
        vi = np.nonzero((Y >= cy0) & (Y < cy0 + size))[0]
        if len(ui) == 0 or len(vi) == 0:
            return
        ci = np.clip(((X[ui] - cx0) / size * n).astype(int), 0, n - 1)
        ri = np.clip(((Y[vi] - cy0) / size * n).astype(int), 0, n - 1)
        img[np.ix_(vi, ui)] = cells[np.ix_(ri, ci)]

    if spec.kind == "checkerboard":
        sq = spec.square_mm
        for j in range(-1, spec.rows):
            for i in range(-1, spec.cols):
                if (i + j) % 2 == 0:
                    paint_cells(i * sq, j * sq, sq, np.zeros((1, 1), np.uint8))
    else:
        d = spec.dictionary_obj()
        nb = d.markerSize + 2
        board = spec.board
        objs = [np.asarray(o, float).reshape(4, 3) for o in board.getObjPoints()]
        ids = np.asarray(board.getIds()).ravel()
        if spec.kind == "charuco":
            sq = spec.square_mm
            centres = np.array([o[:, :2].mean(0) for o in objs])
            white = {(int(c[0] // sq), int(c[1] // sq)) for c in centres}
            for j in range(spec.rows):
                for i in range(spec.cols):
                    if (i, j) not in white:
                        paint_cells(i * sq, j * sq, sq, np.zeros((1, 1), np.uint8))
        for o, mid in zip(objs, ids):
            bits = cv2.aruco.generateImageMarker(d, int(mid), nb, borderBits=1)
            # Corner 0 is the marker's top-left, corner 1 is along +x, corner 3 along +y.
            paint_cells(float(o[0, 0]), float(o[0, 1]), float(o[1, 0] - o[0, 0]), bits)
    if supersample > 1:
        img = cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA)
    A = np.array([[1.0 / px_per_mm, 0.0, 0.5 / px_per_mm + x0], [0.0, 1.0 / px_per_mm, 0.5 / px_per_mm + y0], [0, 0, 1.0]])
    return img, A
