"""Marker layout: which ArUco markers sit where around the trocar.

JSON form::

    {"dictionary": "DICT_4X4_50",
     "markers": [{"id": 2, "size_mm": 3.0, "center_mm": [-4.0, 0, 0]},
                 {"id": 3, "size_mm": 3.0, "center_mm": [4.0, 0, 0], "rotation": [[1,0,0],[0,1,0],[0,0,1]]}]}

Positions are in the trocar frame (origin = trocar entry point, z = trocar axis out of the eye).
A marker lies in its own z = 0 plane facing +z; ``rotation`` (3x3, default identity) maps the
marker's axes into the trocar frame.  Marker-local corners follow OpenCV's IPPE_SQUARE order:
top-left (-s/2, +s/2), top-right, bottom-right, bottom-left.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import TrocarposeError, is_finite_number


def aruco_dictionary(name: str):
    """cv2.aruco predefined dictionary by name ('DICT_4X4_50', ...); clear error for unknown names."""
    import cv2

    key = str(name).strip().upper()
    if not key.startswith("DICT_") or not isinstance(getattr(cv2.aruco, key, None), int):
        names = sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_") and isinstance(getattr(cv2.aruco, n), int))
        raise TrocarposeError(f"unknown ArUco dictionary '{name}' (known: {', '.join(names)})")
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, key))


def square_corners(size_mm: float) -> np.ndarray:
    """(4,3) marker-local corners [mm] in OpenCV's IPPE_SQUARE / detector order."""
    h = size_mm / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


@dataclass
class MarkerSpec:
    """One marker: id, black-square side [mm], centre [mm] and rotation in the trocar frame."""

    id: int
    size_mm: float
    center_mm: np.ndarray
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))

    def corners_trocar(self) -> np.ndarray:
        """(4,3) corners in the trocar frame [mm], detector order."""
        return square_corners(self.size_mm) @ self.rotation.T + self.center_mm

    def T_trocar_marker(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.rotation
        T[:3, 3] = self.center_mm
        return T


@dataclass
class MarkerLayout:
    """Markers around a trocar, and the ArUco dictionary they come from."""

    markers: list[MarkerSpec]
    dictionary: str = "DICT_4X4_50"

    @property
    def ids(self) -> list[int]:
        return [m.id for m in self.markers]

    def get(self, marker_id: int) -> MarkerSpec | None:
        return next((m for m in self.markers if m.id == int(marker_id)), None)

    def without(self, *ids: int) -> "MarkerLayout":
        """The same layout minus some markers (e.g. to test single-marker localisation)."""
        return MarkerLayout([m for m in self.markers if m.id not in ids], self.dictionary)

    def to_dict(self) -> dict:
        out = []
        for m in self.markers:
            d = {"id": m.id, "size_mm": m.size_mm, "center_mm": [float(v) for v in m.center_mm]}
            if not np.allclose(m.rotation, np.eye(3)):
                d["rotation"] = m.rotation.tolist()
            out.append(d)
        return {"dictionary": self.dictionary, "markers": out}

    @classmethod
    def default(cls, offset_mm: float = 4.0, size_mm: float = 3.0, ids=(2, 3)) -> "MarkerLayout":
        """Two 3 mm DICT_4X4_50 markers at x = ∓offset on either side of the trocar hub.

        ±4 mm keeps the marker's inner edge (2.5 mm) clear of the 23G hub (radius 1.215 mm, height
        1.27 mm) even when the hub is seen 45° from its axis.
        """
        return cls(
            [MarkerSpec(int(ids[0]), size_mm, np.array([-offset_mm, 0.0, 0.0])),
             MarkerSpec(int(ids[1]), size_mm, np.array([offset_mm, 0.0, 0.0]))],
            "DICT_4X4_50",
        )


def _err(path, msg) -> TrocarposeError:
    return TrocarposeError(f"{path}: {msg}")


LAYOUT_KEYS = {"dictionary", "markers", "note", "comment", "description"}
# what a key that means a known one tends to contain
KEY_STEMS = {"dictionary": ("dict", "aruco"), "rotation": ("rot", "orient"), "center_mm": ("cent", "pos"),
             "size_mm": ("size", "side", "width", "length"), "markers": ("marker",)}
MARKER_KEYS = {"id", "size_mm", "center_mm", "rotation", "note", "comment"}
MIN_MARKER_MM = 0.2


def _check_keys(d: dict, known: set, path: str, where: str) -> None:
    """A key that is a misspelling of a known one ("dictonary", "sise_mm": the default or nothing
    would be used without a word) is an error; other keys of the user's own (a name, a label) are
    noted as not read."""
    import difflib

    from ..errors import tell

    odd = sorted(k for k in d if k not in known)
    for k in odd:
        near = difflib.get_close_matches(str(k), sorted(known), n=1, cutoff=0.75)
        # "rotation_matrix", "orientation", "dict", "centre": meant as a known key, not read as one
        near += [q for q in sorted(known) if any(s in str(k).lower() for s in KEY_STEMS.get(q, ()))]
        if near:
            raise _err(path, f"{where}unknown key {k!r} (did you mean {near[0]!r}?)")
    if odd:
        tell(f"note: {path}: {where}key(s) {', '.join(map(repr, odd))} not read (a layout reads "
             f"{', '.join(sorted(known))})")


def layout_from_dict(d, path: str = "layout") -> MarkerLayout:
    """Validate a parsed layout; every problem names the marker and the field."""
    if not isinstance(d, dict):
        raise _err(path, "expected a JSON object with 'dictionary' and 'markers'")
    dict_name = d.get("dictionary", "DICT_4X4_50")
    try:
        dictionary = aruco_dictionary(dict_name)
    except TrocarposeError as exc:
        raise _err(path, str(exc)) from None
    n_ids = dictionary.bytesList.shape[0]
    items = d.get("markers")
    if not isinstance(items, list) or not items:
        raise _err(path, "'markers' must be a non-empty list")
    _check_keys(d, LAYOUT_KEYS, path, "")
    markers, seen = [], set()
    for k, m in enumerate(items):
        where = f"markers[{k}]"
        if not isinstance(m, dict):
            raise _err(path, f"{where}: expected an object with 'id', 'size_mm', 'center_mm'")
        _check_keys(m, MARKER_KEYS, path, f"{where}: ")
        mid = m.get("id")
        if isinstance(mid, bool) or not isinstance(mid, (int, float)) or int(mid) != mid:
            raise _err(path, f"{where}: 'id' must be an integer, got {mid!r}")
        mid = int(mid)
        where = f"marker {mid}"
        if not 0 <= mid < n_ids:
            raise _err(path, f"{where}: id out of range for {dict_name} (0..{n_ids - 1})")
        if mid in seen:
            raise _err(path, f"{where}: id listed twice")
        seen.add(mid)
        size = m.get("size_mm")
        if not is_finite_number(size) or size <= 0:
            raise _err(path, f"{where}: 'size_mm' must be a positive number, got {size!r}")
        if size < MIN_MARKER_MM:  # 0.003: metres, not millimetres
            raise _err(path, f"{where}: 'size_mm' {size:g} mm is smaller than any printable marker "
                             f"(< {MIN_MARKER_MM:g} mm): are the layout's lengths in metres? give them in mm")
        try:
            c = np.asarray(m.get("center_mm"), dtype=float).reshape(-1)
        except (TypeError, ValueError):
            c = np.array([])
        if c.size == 2:
            c = np.append(c, 0.0)
        if c.size != 3 or not np.all(np.isfinite(c)):
            raise _err(path, f"{where}: 'center_mm' must be 3 finite numbers, got {m.get('center_mm')!r}")
        R = np.eye(3)
        if m.get("rotation") is not None:
            try:
                R = np.asarray(m["rotation"], dtype=float).reshape(3, 3)
            except (TypeError, ValueError):
                raise _err(path, f"{where}: 'rotation' must be a 3x3 matrix") from None
            if not np.all(np.isfinite(R)) or not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
                raise _err(path, f"{where}: 'rotation' is not a proper rotation matrix")
        # Two markers in one place (a copied entry): every frame would see them disagree and go
        # 'lost' with no hint why.  Only near-coincident centres are refused, since markers on the
        # faces of a small block may lie closer together than their size.
        for other in markers:
            gap = float(np.linalg.norm(other.center_mm - c))
            if gap < 0.25 * min(other.size_mm, float(size)):
                raise _err(path, f"{where}: 'center_mm' lies {gap:.3g} mm from marker {other.id}'s (the same place?)")
            # Two markers in one plane whose centres are closer than half their sizes' sum overlap
            # (a printed board would cover one with the other).
            n, d = R[:, 2], c - other.center_mm
            if abs(float(n @ other.rotation[:, 2])) > 0.999 and abs(float(d @ n)) < 0.05:
                if float(np.linalg.norm(d - (d @ n) * n)) < 0.5 * (float(size) + other.size_mm):
                    raise _err(path, f"{where}: overlaps marker {other.id} (centres {gap:.3g} mm apart in one plane, "
                                     f"sizes {float(size):g} and {other.size_mm:g} mm)")
        markers.append(MarkerSpec(mid, float(size), c, R))
    return MarkerLayout(markers, str(dict_name).strip().upper())


def load_layout(path: str | Path) -> MarkerLayout:
    """Read a layout JSON file (see module docstring); one-line TrocarposeError when malformed."""
    path = Path(path)
    if not path.exists():
        raise TrocarposeError(f"{path}: layout file not found")
    if path.is_dir():
        raise TrocarposeError(f"{path}: is a folder, expected a layout JSON file")
    try:
        d = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise TrocarposeError(f"{path}: invalid JSON ({exc.msg} at line {exc.lineno})") from None
    except UnicodeDecodeError:
        raise TrocarposeError(f"{path}: not a text file") from None
    return layout_from_dict(d, str(path))


def save_layout(layout: MarkerLayout, path: str | Path) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(layout.to_dict(), indent=2) + "\n")
