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
"""

from __future__ import annotations

import numpy as np

Variant = tuple[bool, bool, bool]

MODES: dict[str, list[Variant]] = {
    "none": [(False, False, False)],
    "flip4": [(False, False, False), (True, False, False), (False, True, False), (True, True, False)],
    "d4": [(fx, fy, tr) for tr in (False, True) for fy in (False, True) for fx in (False, True)],
}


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
