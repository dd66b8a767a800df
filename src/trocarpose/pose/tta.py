"""Test-time augmentation of the pose network by the symmetries of the square crop.

Mirroring a crop about its vertical centre line, together with negating the x channel of the
positional encoding, shows the network exactly the image a camera would see of the mirrored world
(x -> -x about the principal point): the trocar is itself mirror-symmetric about any plane through
its axis, so the mirrored image is a valid trocar whose allocentric axis is diag(-1, 1, 1) a.  The
same holds for mirroring y and for transposing the crop (swapping x and y, with the two encoding
channels swapped).  The eight elements of this dihedral group D4 give eight looks at one crop;
their codebook similarities are averaged after mapping every codebook entry a to the entry nearest
g(a), and their masks and (δx, δy, δz) are mapped back and averaged.  This is the usual flip TTA
of detection/segmentation networks (e.g. Krizhevsky et al. 2012, test-time "10 crops"), made exact
for a pose output by transforming the pose with the image.

A variant is (flip_x, flip_y, transpose), applied in that order to the crop; its action on an
allocentric axis is a -> T(M a) with M = diag(±1, ±1, 1) and T the x/y swap.

A full rotation (the "so3" codebook of an object without the trocar's symmetry) maps as R -> G R
only for the four proper elements (det G = +1: the rotations of the crop by 0, 90, 180, 270°, mode
"rot4"): a mirrored crop shows the mirror image of the object, which is the image of no rotation
of a chiral object, so "flip4" and "d4" are refused for so3 (:func:`check_mode`).
"""

from __future__ import annotations

import numpy as np

Variant = tuple[bool, bool, bool]

MODES: dict[str, list[Variant]] = {
    "none": [(False, False, False)],
    "flip4": [(False, False, False), (True, False, False), (False, True, False), (True, True, False)],
    "d4": [(fx, fy, tr) for tr in (False, True) for fy in (False, True) for fx in (False, True)],
    # the rotations of the crop (identity, 180°, and the two 90° turns: mirror x or y, then swap)
    "rot4": [(False, False, False), (True, True, False), (True, False, True), (False, True, True)],
}


def is_proper(v: Variant) -> bool:
    """Whether a variant turns the crop (det +1) rather than mirroring it."""
    return sum(v) % 2 == 0


def modes_for(codebook: str) -> list[str]:
    """The TTA modes valid for a codebook mode: all for "s2" (the trocar is mirror-symmetric about
    any plane through its axis), the crop's rotations only for "so3"."""
    return list(MODES) if codebook == "s2" else [m for m, vs in MODES.items() if all(is_proper(v) for v in vs)]


def check_mode(mode: str, codebook: str) -> None:
    """ValueError when a TTA mode is unknown or mirrors the crop for an so3 codebook."""
    variants(mode)
    if mode not in modes_for(codebook):
        raise ValueError(f"test-time augmentation {mode!r} mirrors the crop, which shows an object without the "
                         f"trocar's symmetry as one that does not exist; a {codebook} codebook takes "
                         f"{' or '.join(modes_for(codebook))}")


def variants(mode: str) -> list[Variant]:
    """The crop transforms of a TTA mode ("none", "flip4" or "d4")."""
    try:
        return MODES[mode]
    except KeyError:
        raise ValueError(f"unknown test-time augmentation {mode!r} (choose from {', '.join(MODES)})") from None


def augment_batch(x: np.ndarray, vs: list[Variant]) -> np.ndarray:
    """Network inputs (B,5,N,N) [BGR, pe_x, pe_y] -> (V*B,5,N,N), variant-major."""
    out = []
    for fx, fy, tr in vs:
        v = x
        if fx:
            v = v[:, :, :, ::-1].copy()
            v[:, 3] *= -1.0
        if fy:
            v = v[:, :, ::-1, :].copy()
            v[:, 4] *= -1.0
        if tr:
            v = v.transpose(0, 1, 3, 2)[:, [0, 1, 2, 4, 3]]
        out.append(np.ascontiguousarray(v, dtype=np.float32))
    return np.concatenate(out, axis=0)


def act_on_axes(a: np.ndarray, v: Variant) -> np.ndarray:
    """g(a) for allocentric axes (...,3): mirror x and/or y, then swap x and y."""
    fx, fy, tr = v
    b = np.array(a, dtype=float, copy=True)
    if fx:
        b[..., 0] *= -1.0
    if fy:
        b[..., 1] *= -1.0
    if tr:
        b = b[..., [1, 0, 2]]
    return b


def act_on_rotations(R: np.ndarray, v: Variant) -> np.ndarray:
    """G R for allocentric rotations (...,3,3) and a proper variant: each column moves as an axis."""
    return np.swapaxes(act_on_axes(np.swapaxes(np.asarray(R, dtype=float), -1, -2), v), -1, -2)


def unact_on_axes(b: np.ndarray, v: Variant) -> np.ndarray:
    """g^-1(b): the inverse of :func:`act_on_axes` (swap first, then mirror)."""
    fx, fy, tr = v
    a = np.array(b, dtype=float, copy=True)
    if tr:
        a = a[..., [1, 0, 2]]
    if fx:
        a[..., 0] *= -1.0
    if fy:
        a[..., 1] *= -1.0
    return a


def entry_maps(axes: np.ndarray, knn, vs: list[Variant]) -> np.ndarray:
    """(V,n) index of the codebook entry nearest g_v(a_i) for each entry axis a_i (n,3).

    ``knn``: an object with ``query(points (m,3), k=1) -> (dist, idx)`` over the same axes.  The
    codebook cap is symmetric about the pole, so g(a) stays inside it (up to one spacing at the rim).
    """
    maps = []
    for v in vs:
        _, idx = knn.query(act_on_axes(axes, v), k=1)
        maps.append(np.asarray(idx, dtype=np.int64).reshape(-1))
    return np.stack(maps)


def rotation_entry_maps(rotations: np.ndarray, rknn, vs: list[Variant]) -> np.ndarray:
    """(V,n) index of the codebook entry geodesically nearest G_v R_i for each entry rotation R_i
    (n,3,3); ``rknn``: a :class:`~trocarpose.geometry.RotationKNN` over the same rotations.  Only
    proper variants (:func:`check_mode`)."""
    maps = []
    for v in vs:
        if not is_proper(v):
            raise ValueError(f"variant {v} mirrors the crop: no rotation maps it")
        _, idx = rknn.query(act_on_rotations(rotations, v), k=1)
        maps.append(np.asarray(idx, dtype=np.int64).reshape(-1))
    return np.stack(maps)


def matcher_maps(matcher, vs: list[Variant]) -> np.ndarray:
    """The entry maps of a :class:`~trocarpose.pose.codebook.CodebookMatcher` under TTA views:
    by axis for s2, by full rotation for so3."""
    if matcher.mode == "so3":
        return rotation_entry_maps(matcher.entries, matcher.rknn, vs)
    return entry_maps(matcher.axes, matcher.knn, vs)


def combine_similarities(sims: np.ndarray, maps: np.ndarray) -> np.ndarray:
    """Mean over variants of sims_v[map_v] (V,n) -> (n,): the similarity of each entry a to g_v(a)."""
    return np.take_along_axis(np.asarray(sims, float), maps, axis=1).mean(axis=0)


def unmap_masks(m: np.ndarray, vs: list[Variant]) -> np.ndarray:
    """Per-variant mask maps (V,C,N,N) back in the original crop, averaged (C,N,N)."""
    out = []
    for mv, (fx, fy, tr) in zip(m, vs):
        if tr:
            mv = mv.transpose(0, 2, 1)
        if fy:
            mv = mv[:, ::-1, :]
        if fx:
            mv = mv[:, :, ::-1]
        out.append(mv)
    return np.mean(out, axis=0)


def unmap_deltas_each(d: np.ndarray, vs: list[Variant]) -> np.ndarray:
    """Per-variant (δx, δy, δz) (V,3) mapped back into the original crop (V,3), not averaged."""
    out = np.array(d, dtype=float, copy=True).reshape(len(vs), 3)
    for dv, (fx, fy, tr) in zip(out, vs):
        if tr:
            dv[[0, 1]] = dv[[1, 0]]
        if fx:
            dv[0] = -dv[0]
        if fy:
            dv[1] = -dv[1]
    return out


def unmap_deltas(d: np.ndarray, vs: list[Variant]) -> np.ndarray:
    """Per-variant (δx, δy, δz) (V,3) back in the original crop, averaged (3,)."""
    return unmap_deltas_each(d, vs).mean(axis=0)


def unmap_axes(r: np.ndarray, vs: list[Variant]) -> np.ndarray:
    """Per-variant regressed allocentric axes (V,3) back to the original crop, mean direction (3,)."""
    m = np.sum([unact_on_axes(rv / max(float(np.linalg.norm(rv)), 1e-12), v) for rv, v in zip(r, vs)], axis=0)
    return m / max(float(np.linalg.norm(m)), 1e-12)
