"""The orientation codebook: sampled orientations, their learnt embeddings, and matching.

SC6D (Cai et al., 3DV 2022, §3.3) embeds every sampled rotation with an MLP and matches the
image's rotation embedding against them by cosine similarity.  A trocar is symmetric about its
z-axis, so its observable orientation is a point of S² (mode ``"s2"``): a Fibonacci cap of
directions around the camera-facing pole in the allocentric frame.  Mode ``"so3"`` keeps
SC6D's full-rotation codebook (Super-Fibonacci samples) for objects without that symmetry.

This module is numpy-only so that inference does not need torch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import (R_from_axis, R_to_quat, RotationKNN, SphereKNN, fibonacci_sphere, project_to_SO3, roll_error_deg,
                        spacing_stats_deg, super_fibonacci_so3)
from ..geometry.symmetry import readings

MODES = ("s2", "so3")


def cap_directions(n: int, cap_deg: float, pole: np.ndarray) -> np.ndarray:
    """n unit vectors (n,3) spread uniformly over the cap of half-angle ``cap_deg`` around ``pole`` (3,)."""
    d = fibonacci_sphere(n, min_z=float(np.cos(np.radians(min(cap_deg, 180.0)))))
    return d @ R_from_axis(np.asarray(pole, dtype=float)).T


def n_for_spacing(spacing_deg: float, cap_deg: float) -> int:
    """Number of Fibonacci points giving about ``spacing_deg`` nearest-neighbour spacing on a cap.

    A cap of solid angle Ω = 2π(1 - cos θ) holds ≈ Ω / s² points at spacing s [rad] (the lattice's
    cells are nearly equal-area; González, Math. Geosci. 2010).
    """
    omega = 2.0 * np.pi * (1.0 - np.cos(np.radians(min(cap_deg, 180.0))))
    return int(np.ceil(omega / np.radians(spacing_deg) ** 2))


def build_codebook(mode: str, n: int, cap_deg: float = 120.0, pole=(0.0, 0.0, -1.0)) -> np.ndarray:
    """Codebook entries: (n,3) unit axes for ``"s2"``, (n,3,3) rotations for ``"so3"``."""
    if mode == "s2":
        return cap_directions(n, cap_deg, np.asarray(pole, dtype=float))
    if mode == "so3":
        return super_fibonacci_so3(n)
    raise ValueError(f"unknown codebook mode '{mode}' (expected s2 or so3)")


def codebook_inputs(mode: str, entries: np.ndarray) -> np.ndarray:
    """The MLP's input per entry: the axis (n,3) for s2; the first two columns of R (n,6) for so3
    (the continuous 6-D rotation representation of Zhou et al., CVPR 2019)."""
    entries = np.asarray(entries, dtype=float)
    if mode == "s2":
        return entries.reshape(-1, 3)
    return np.concatenate([entries[:, :, 0], entries[:, :, 1]], axis=1)


def entry_axes(mode: str, entries: np.ndarray) -> np.ndarray:
    """Symmetry axis (n,3) of each entry (the z column of a rotation)."""
    entries = np.asarray(entries, dtype=float)
    return entries if mode == "s2" else entries[:, :, 2]


def neighbor_table(mode: str, entries: np.ndarray, k: int) -> np.ndarray:
    """Indices (n,k) of each entry's k nearest entries (itself first), by axis angle for s2 and by
    geodesic angle (|q1·q2| = cos(θ/2)) for so3."""
    if mode == "s2":
        _, idx = SphereKNN(entries).query(entries, k=k)
        return idx.astype(np.int32)
    # a k-d tree on ±quaternions: seconds for a 160k-entry book, where sorting every row took 20 min
    _, idx = RotationKNN(entries).query(entries, k=k)
    return np.asarray(idx, dtype=np.int32).reshape(len(entries), -1)


def spacing_deg(mode: str, entries: np.ndarray) -> float:
    """Mean nearest-neighbour angle [deg] of the codebook (axis angle for s2, geodesic for so3)."""
    if mode == "s2":
        return spacing_stats_deg(entries)[0]
    q = R_to_quat(entries)
    rng = np.random.default_rng(0)
    sub = q[rng.choice(len(q), size=min(len(q), 512), replace=False)]
    dots = np.abs(sub @ q.T)
    dots[dots > 1 - 1e-12] = -1.0
    return float(np.degrees(2.0 * np.arccos(np.clip(dots.max(axis=1), 0, 1))).mean())


@dataclass
class Match:
    """Result of matching one embedding.  ``orientation`` is an axis (3,) for s2 or R (3,3) for so3,
    in the allocentric frame; similarities are cosine similarities in [-1, 1]."""

    index: int
    orientation: np.ndarray
    similarity: float
    margin: float
    spread_deg: float
    # so3 only: the same spread of the roll about the model z (NaN for s2, where it is unobservable)
    roll_spread_deg: float = float("nan")


class CodebookMatcher:
    """Cosine-similarity matching of rotation embeddings against an embedded codebook.

    entries: (n,3) axes or (n,3,3) rotations; embeddings: (n,D), normalised here; neighbors: (n,k)
    table from :func:`neighbor_table`.  ``refine_temperature`` weights the best entry's neighbours
    by exp((s_i - s_best) / T) for the sub-spacing mean; ``margin_exclusion_deg``: entries closer
    than this to the best count as the same mode when computing the margin.  ``symmetry``: the
    object's (:class:`trocarpose.geometry.symmetry.Symmetry`); the look-alike readings of a
    symmetric object are one mode, not a rival, for the margin and the spread.
    """

    def __init__(self, mode: str, entries: np.ndarray, embeddings: np.ndarray, neighbors: np.ndarray,
                 refine_temperature: float = 0.02, spread_temperature: float = 0.05, spread_k: int = 32,
                 margin_exclusion_deg: float = 10.0, spacing_deg: float | None = None, symmetry=None):
        if mode not in MODES:
            raise ValueError(f"unknown codebook mode {mode!r} (expected {' or '.join(MODES)})")
        self.mode = mode
        self.entries = np.asarray(entries, dtype=float)
        want = (3,) if mode == "s2" else (3, 3)
        if self.entries.ndim != 1 + len(want) or self.entries.shape[1:] != want or not len(self.entries):
            raise ValueError(f"codebook mode {mode!r} needs entries of shape (n, {', '.join(map(str, want))}), "
                             f"got {self.entries.shape}")
        e = np.asarray(embeddings, dtype=np.float32)
        self.neighbors = np.asarray(neighbors, dtype=np.int64)
        if e.ndim != 2 or len(e) != len(self.entries) or self.neighbors.ndim != 2 or len(self.neighbors) != len(e):
            raise ValueError(f"codebook arrays disagree: {len(self.entries)} entries, embeddings {e.shape}, "
                             f"neighbours {self.neighbors.shape}")
        with np.errstate(invalid="ignore", divide="ignore"):  # a diverged run's NaN: its trainer says so
            self.embeddings = e / np.linalg.norm(e, axis=1, keepdims=True)
        self.axes = entry_axes(mode, self.entries)
        self.knn = SphereKNN(self.axes)
        self.rknn = RotationKNN(self.entries) if mode == "so3" else None
        self._spacing = spacing_deg
        self.refine_temperature = float(refine_temperature)
        self.spread_temperature = float(spread_temperature)
        self.spread_k = int(spread_k)
        self.excl_deg = float(margin_exclusion_deg)
        self.cos_excl = float(np.cos(np.radians(margin_exclusion_deg)))
        # the symmetries that change what this codebook reads (geometry.symmetry.readings: so3 all
        # of them, s2 a half turn that puts the axis upside down); None: the identity only
        self.sym_R = None
        if symmetry is not None and symmetry.discrete:
            R = readings(symmetry, mode)
            self.sym_R = R if len(R) > 1 else None
        self._twins = self.sym_R if self.sym_R is not None else np.eye(3)[None]
        self._flips = bool(np.any(self._twins[:, 2, 2] < 0))  # a reading that is the axis upside down

    def __len__(self) -> int:
        return len(self.entries)

    @property
    def spacing(self) -> float:
        """Mean nearest-neighbour angle of the entries [deg] (geodesic for so3)."""
        if self._spacing is None:
            self._spacing = spacing_deg(self.mode, self.entries)
        return float(self._spacing)

    def reach_deg(self, k: int) -> float:
        """The angle [deg] that a k-nearest-neighbour search reaches on an S² lattice of this
        codebook's spacing s: a cap of half-angle θ holds 2π(1 - cos θ) / s² points.  In so3 mode
        the search takes every entry within it, whatever its roll: the k nearest *axes* of an SO(3)
        book carry about k different rolls, so the true one is often not among them."""
        s = np.radians(self.spacing)
        return float(np.degrees(np.arccos(np.clip(1.0 - max(int(k), 1) * s * s / (2.0 * np.pi), -1.0, 1.0))))

    def candidates_near(self, axis_allo: np.ndarray, k: int) -> np.ndarray:
        """Indices of the k entries whose axes are nearest to an allocentric axis (3,); in so3 mode,
        every entry whose axis is within :meth:`reach_deg` (k) of it (all rolls).  For an object
        that turns over, those of the axis upside down too: a track or a regressed axis may hold
        that reading, outside an s2 codebook's cap."""
        a = np.asarray(axis_allo, dtype=float)
        cand = self._near_axis(a, k)
        return np.union1d(cand, self._near_axis(-a, k)) if self._flips else cand

    def _near_axis(self, axis_allo: np.ndarray, k: int) -> np.ndarray:
        k = int(min(max(k, 1), len(self)))
        if self.mode == "so3":
            idx = self.knn.within(axis_allo, self.reach_deg(k))
            if len(idx):
                return idx
        _, idx = self.knn.query(axis_allo, k=k)
        return np.atleast_1d(idx)

    def candidates_near_rotation(self, R_allo: np.ndarray, k: int) -> np.ndarray:
        """so3 mode: indices of the entries within :meth:`reach_deg` (k), geodesic, of an allocentric
        rotation (3,3) or of any of its look-alike readings (at least the nearest one)."""
        if self.rknn is None:
            raise ValueError("candidates_near_rotation needs an so3 codebook")
        R_allo = np.asarray(R_allo, dtype=float)
        idx = self.rknn.within(R_allo, self.reach_deg(k))
        for S in self._twins[1:]:
            idx = np.union1d(idx, self.rknn.within(R_allo @ S, self.reach_deg(k)))
        return idx if len(idx) else np.atleast_1d(self.rknn.query(R_allo, 1)[1])

    def prior_angles(self, axis_allo: np.ndarray | None = None, R_allo: np.ndarray | None = None) -> np.ndarray:
        """(n,) [rad] each entry's angle from a temporal prior: geodesic from a whole rotation R_allo
        (3,3) (so3), else the axis angle from axis_allo (3,), to its nearest look-alike reading."""
        if R_allo is not None:
            R_allo = np.asarray(R_allo, dtype=float)
            return np.min([2.0 * np.arccos(np.clip(np.abs(self.rknn.quats @ R_to_quat(R_allo @ S)), 0.0, 1.0))
                           for S in self._twins], axis=0)
        cos = self.axes @ np.asarray(axis_allo, dtype=float)
        return np.arccos(np.clip(np.abs(cos) if self._flips else cos, -1.0, 1.0))

    def similarities(self, embedding: np.ndarray) -> np.ndarray:
        """Cosine similarity (n,) of one embedding (D,) with every entry, or (m,n) for (m,D)."""
        v = np.asarray(embedding, dtype=np.float32)
        v = v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)
        if v.ndim == 1:
            return self.embeddings @ v
        # One matrix-vector product per row, not one matrix product: a BLAS gemm wakes OpenBLAS's
        # thread pool, whose spinning threads then slow the next ONNX Runtime calls ~1.7x (measured
        # with `trocarpose eval`); gemv stays on the calling thread.
        return np.stack([self.embeddings @ r for r in v])

    def match(self, embedding: np.ndarray, candidates: np.ndarray | None = None) -> Match:
        """Best entry (restricted to ``candidates`` indices if given), refined by its neighbours."""
        return self.match_similarities(self.similarities(embedding), candidates)

    def match_similarities(self, sims: np.ndarray, candidates: np.ndarray | None = None) -> Match:
        """:meth:`match` from precomputed similarities (n,), e.g. averaged over test-time views."""
        sims = np.asarray(sims, dtype=float).reshape(-1)
        if sims.shape[0] != len(self):
            raise ValueError(f"similarities: {sims.shape[0]} values for a codebook of {len(self)}")
        if candidates is not None:
            cand = np.asarray(candidates, dtype=np.int64)
            s_c = sims[cand]
        else:
            cand = np.arange(len(sims))
            s_c = sims
        j = int(np.argmax(s_c))
        best = int(cand[j])
        s_best = float(s_c[j])
        # Sub-spacing refinement: similarity-weighted mean of the best entry's neighbours.
        nb = self.neighbors[best]
        w = np.exp((sims[nb] - s_best) / self.refine_temperature)
        orient = self._weighted_mean(nb, w)
        margin = self.mode_margin(sims, best, cand)
        # Spread: softmax-weighted RMS axis angle of the top-k matches around the estimate (around
        # its look-alike reading nearest each match, for a symmetric object).
        k = min(self.spread_k, len(cand))
        top = cand[np.argpartition(-s_c, k - 1)[:k]]
        wt = np.exp((sims[top] - s_best) / self.spread_temperature)
        ref = orient if self.sym_R is None else self._readings_near(orient, top)  # (k,3) axes or (k,3,3)
        axis = ref if self.mode == "s2" else ref[..., 2]
        ang = np.arctan2(np.linalg.norm(np.cross(self.axes[top], axis), axis=1),
                         self.axes[top] @ axis if axis.ndim == 1 else np.sum(self.axes[top] * axis, axis=1))
        spread = float(np.degrees(np.sqrt(np.sum(wt * ang**2) / np.sum(wt))))
        roll = float("nan")
        if self.mode != "s2":
            roll = float(np.sqrt(np.sum(wt * roll_error_deg(ref, self.entries[top]) ** 2) / np.sum(wt)))
        return Match(best, orient, s_best, margin, spread, roll)

    def _readings_near(self, orient: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """orient's look-alike reading nearest each entry idx (k,): (k,3) axes or (k,3,3) rotations."""
        if self.mode == "s2":
            return np.where((self.entries[idx] @ orient)[:, None] >= 0, orient, -orient)
        eq = orient @ self.sym_R  # (S,3,3)
        cos = np.einsum("sij,kij->ks", eq, self.entries[idx])  # 1 + 2 cos(geodesic)
        return eq[np.argmax(cos, axis=1)]

    def mode_margin(self, sims: np.ndarray, best: int, candidates: np.ndarray | None = None) -> float:
        """Similarity of entry ``best`` minus the best similarity of a *different* mode (entries
        farther than ``margin_exclusion_deg`` from it: by axis for s2, geodesic for so3), among
        ``candidates`` or, when they are all one mode (a temporal k-NN search), in the whole
        codebook: a better mode elsewhere must still lower the confidence.  sims: (n,) over the whole codebook."""
        sims = np.asarray(sims, dtype=float).reshape(-1)
        if self.rknn is None:
            far = self.axes @ self.axes[best] < self.cos_excl
            if self._flips:  # upside down is the same reading
                far &= self.axes @ -self.axes[best] < self.cos_excl
        else:  # a full rotation: the same axis at another roll is another mode (a near-symmetric CAD model)
            far = np.abs(self.rknn.quats @ self.rknn.quats[best]) < np.cos(np.radians(self.excl_deg) / 2.0)
            for S in self._twins[1:]:  # a look-alike reading is not a rival
                far &= np.abs(self.rknn.quats @ R_to_quat(self.entries[best] @ S)) < np.cos(np.radians(self.excl_deg) / 2.0)
        if candidates is not None:
            cand = np.asarray(candidates, dtype=np.int64)
            if np.any(far[cand]):
                return float(sims[best] - sims[cand][far[cand]].max())
        if not np.any(far):  # a codebook of one mode (tiny test books)
            return float(sims[best] + 1.0)
        return float(sims[best] - sims[far].max())

    def _weighted_mean(self, idx: np.ndarray, w: np.ndarray) -> np.ndarray:
        if self.mode == "s2":
            m = (w[:, None] * self.entries[idx]).sum(axis=0)
            return m / np.linalg.norm(m)
        # Chordal L2 mean of rotations, projected back onto SO(3) (Hartley et al., IJCV 2013, §5.3).
        Rm = np.einsum("i,ijk->jk", w / w.sum(), self.entries[idx])
        return project_to_SO3(Rm)
