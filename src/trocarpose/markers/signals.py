"""Position time series: CSV I/O, NaN removal, Savitzky–Golay smoothing, clock synchronisation,
resampling to a common grid.

CSV form: a header with ``timestamp_s,x_mm,y_mm,z_mm`` and any extra columns, which are kept
(as strings) through reading, cleaning and writing.  Empty cells and ``nan`` read as NaN.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import TrocarposeError
from ..io.text import read_csv_text

XYZ = ("x_mm", "y_mm", "z_mm")


@dataclass
class TimeSeries:
    """t: (N,) [s]; xyz: (N,3) [mm] (NaN where unknown); extra: {column: (N,) str array}."""

    t: np.ndarray
    xyz: np.ndarray
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    columns: list[str] = field(default_factory=list)  # original column order, for writing back
    name: str = ""

    def __post_init__(self):
        self.t = np.asarray(self.t, dtype=float).reshape(-1)
        self.xyz = np.asarray(self.xyz, dtype=float).reshape(-1, 3)
        if len(self.t) != len(self.xyz):
            raise ValueError("t and xyz lengths differ")
        self.extra = {k: np.asarray(v, dtype=object) for k, v in self.extra.items()}
        if not self.columns:
            self.columns = ["timestamp_s", *XYZ, *self.extra]

    def __len__(self) -> int:
        return len(self.t)

    def subset(self, mask: np.ndarray) -> "TimeSeries":
        mask = np.asarray(mask)
        return TimeSeries(self.t[mask], self.xyz[mask], {k: v[mask] for k, v in self.extra.items()}, list(self.columns), self.name)

    def column(self, name: str) -> np.ndarray:
        if name not in self.extra:
            raise TrocarposeError(f"{self.name or 'series'}: no column '{name}'")
        return self.extra[name]

    @property
    def valid(self) -> np.ndarray:
        return np.isfinite(self.t) & np.all(np.isfinite(self.xyz), axis=1)


def _num(cell: str) -> float:
    s = cell.strip()
    if s == "" or s.lower() in ("nan", "na", "null", "none"):
        return np.nan
    return float(s)


def _decimals(cell: str) -> int:
    c = cell.strip()
    return len(c.split(".", 1)[1]) if "." in c else 0


def cut_last_row(text: str, rows: list[list[str]]) -> bool:
    """Whether a CSV's last row is a file cut short mid-write (a copy, a recording stopped): no line
    end after it, and fewer fields than the header, or a last cell empty where no row before is,
    or one with fewer decimals than that column's fixed format in every row before that jumps
    away from its neighbours (``166.35`` cut to ``16``, which reads as a number), judged from 3
    rows or more."""
    if not text or text.endswith(("\n", "\r")) or len(rows) < 2:
        return False
    last = rows[-1]
    if len(last) < len(rows[0]):
        return True
    k = len(last) - 1
    before = [r[k] for r in rows[1:-1] if len(r) > k]
    if len(before) < 3 or not all(c.strip() for c in before):  # too few rows to know a fixed format
        return False
    if not last[k].strip():
        return True
    formats = {_decimals(c) for c in before}
    if len(formats) != 1 or _decimals(last[k]) >= formats.pop():
        return False
    # and it jumps: a number cut short loses digits before the point too (166.35 -> 16), where a
    # typed or %g-written value that drops a trailing zero stays beside its neighbours
    try:
        col = np.array([float(c) for c in before])
    except ValueError:
        return False
    try:
        v = float(last[k])
    except ValueError:
        return True  # "-" or "1.": a number's first characters
    if not (np.all(np.isfinite(col)) and np.isfinite(v)):
        return False  # a "nan" cell is a reading, not a cut
    step = float(np.median(np.abs(np.diff(col)))) if len(col) > 1 else 0.0
    return abs(v - col[-1]) > max(10.0 * step, 1e-9)


def read_timeseries(path: str | Path) -> TimeSeries:
    """Read a ``timestamp_s,x_mm,y_mm,z_mm[,...]`` CSV; missing columns or text in number cells
    raise TrocarposeError naming the file, line and column."""
    path = Path(path)
    text = read_csv_text(path)
    lines = text.splitlines()
    rows = list(csv.reader(lines))
    # Our writers end every row with a newline; a last row without one that is short of the
    # header's fields, or of its column's format, is a file cut short, not a short row.
    if cut_last_row(text, [r for r in rows if any(c.strip() for c in r)]):
        raise TrocarposeError(f"{path}: line {len(lines)}: the file ends in the middle of a row (cut short?)")
    while rows and not any(c.strip() for c in rows[0]):
        rows.pop(0)
    if not rows:
        raise TrocarposeError(f"{path}: empty file")
    header = [c.strip() for c in rows[0]]
    missing = [c for c in ("timestamp_s", *XYZ) if c not in header]
    if missing:
        raise TrocarposeError(f"{path}: missing column(s) {', '.join(missing)} (header: {','.join(header)})")
    idx = {c: i for i, c in enumerate(header)}
    t, xyz, extra = [], [], {c: [] for c in header if c not in ("timestamp_s", *XYZ)}
    for ln, r in enumerate(rows[1:], start=2):
        if not any(c.strip() for c in r):
            continue
        if len(r) > len(header):  # two rows run together (a file cut and appended to), not a short row
            raise TrocarposeError(f"{path}: line {ln}: {len(r)} fields, the header has {len(header)}")
        r = r + [""] * (len(header) - len(r))
        col = "timestamp_s"
        try:
            t.append(_num(r[idx[col]]))
            vals = []
            for col in XYZ:
                vals.append(_num(r[idx[col]]))
            xyz.append(vals)
        except ValueError:
            raise TrocarposeError(f"{path}: line {ln}: '{r[idx[col]]}' in column {col} is not a number") from None
        for c in extra:
            extra[c].append(r[idx[c]].strip())
    return TimeSeries(np.array(t), np.array(xyz).reshape(-1, 3), {c: np.array(v, dtype=object) for c, v in extra.items()}, header, str(path))


def _fmt(v: float) -> str:
    return "" if not np.isfinite(v) else f"{v:.6f}"


def write_timeseries(ts: TimeSeries, path: str | Path) -> None:
    """Write with the series' column order; NaN positions become empty cells."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cols = list(ts.columns) if ts.columns else ["timestamp_s", *XYZ, *ts.extra]
    for c in ts.extra:
        if c not in cols:
            cols.append(c)
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for i in range(len(ts)):
            row = []
            for c in cols:
                if c == "timestamp_s":
                    row.append(_fmt(ts.t[i]))
                elif c in XYZ:
                    row.append(_fmt(ts.xyz[i, XYZ.index(c)]))
                else:
                    row.append(ts.extra[c][i] if c in ts.extra else "")
            w.writerow(row)


def drop_nan(ts: TimeSeries) -> tuple[TimeSeries, int]:
    """Rows with a NaN timestamp or coordinate removed, and how many were dropped."""
    ok = ts.valid
    return ts.subset(ok), int((~ok).sum())


def require_numbers(ts: TimeSeries) -> None:
    """TrocarposeError naming the file and column when a column (timestamp or coordinate) holds
    no number in any row: an empty z_mm column otherwise left no valid row, said as a count."""
    for col, v in (("timestamp_s", ts.t), *zip(XYZ, ts.xyz.T)):
        if len(ts) and not np.isfinite(v).any():
            raise TrocarposeError(f"{ts.name or 'stream'}: column {col} has no numbers (all {len(ts)} rows empty or NaN)")


def sort_unique(ts: TimeSeries) -> TimeSeries:
    """Sorted by time with repeated rows removed, as interpolation needs.  Two rows at one time
    with different positions are a TrocarposeError: which one is right cannot be known."""
    order = np.argsort(ts.t, kind="stable")
    s = ts.subset(order)
    keep = np.concatenate([[True], np.diff(s.t) > 0]) if len(s) else np.zeros(0, bool)
    rep = np.flatnonzero(~keep)
    differ = rep[np.any(np.abs(s.xyz[rep] - s.xyz[rep - 1]) > 1e-6, axis=1)] if rep.size else rep
    if differ.size:
        k = differ[0]
        raise TrocarposeError(f"{ts.name or 'stream'}: {differ.size} timestamp(s) given twice with different "
                              f"positions, first at {s.t[k]:.6f} s ({np.round(s.xyz[k - 1], 3).tolist()} and "
                              f"{np.round(s.xyz[k], 3).tolist()} mm)")
    return s.subset(keep)


def median_spacing(ts: TimeSeries) -> float:
    """Median time between consecutive finite samples [s] (inf for fewer than 2)."""
    s = sort_unique(drop_nan(ts)[0])
    return float(np.median(np.diff(s.t))) if len(s) > 1 else np.inf


def savgol(xyz: np.ndarray, window: int = 11, polyorder: int = 2) -> np.ndarray:
    """Savitzky–Golay smoothing (Savitzky & Golay, Anal. Chem. 36(8), 1964) along axis 0 of a
    uniformly sampled (N,3) array, via scipy.signal.savgol_filter.  The window shrinks (odd,
    > polyorder) for short series; NaN runs split the series into segments smoothed separately."""
    from scipy.signal import savgol_filter

    xyz = np.asarray(xyz, dtype=float)
    out = xyz.copy()
    ok = np.all(np.isfinite(xyz), axis=1)
    # contiguous finite segments
    edges = np.flatnonzero(np.diff(np.concatenate([[0], ok.astype(int), [0]])))
    for a, b in zip(edges[::2], edges[1::2]):
        n = b - a
        w = min(int(window), n)
        w -= 1 - w % 2  # an even window centres the fit between two samples: half a sample's shift
        if w <= polyorder:
            continue
        out[a:b] = savgol_filter(xyz[a:b], w, polyorder, axis=0, mode="interp")
    return out


def resample(ts: TimeSeries, grid: np.ndarray, max_gap_s: float = 0.1) -> np.ndarray:
    """Linear interpolation of a series' finite samples at ``grid`` (M,) [s] -> (M,3) [mm];
    NaN outside the series' span and inside gaps longer than ``max_gap_s``."""
    s, _ = drop_nan(ts)
    s = sort_unique(s)
    out = np.full((len(grid), 3), np.nan)
    if len(s) < 2:
        return out
    for k in range(3):
        out[:, k] = np.interp(grid, s.t, s.xyz[:, k], left=np.nan, right=np.nan)
    j = np.searchsorted(s.t, grid)
    inside = (j > 0) & (j < len(s))
    gap = np.full(len(grid), np.inf)
    gap[inside] = s.t[j[inside]] - s.t[j[inside] - 1]
    exact = np.isin(grid, s.t)
    # A gap of exactly max_gap_s (a 10-Hz stream at 0.1 s) is not longer; the float differences
    # of sample times must not say it is.
    out[(gap > max_gap_s * (1.0 + 1e-9) + 1e-12) & ~exact] = np.nan
    return out


def common_grid(t0: float, t1: float, dt: float = 0.01) -> np.ndarray:
    """Grid k·dt covering [t0, t1] (aligned to multiples of dt so that grids are reproducible)."""
    if not (np.isfinite(dt) and dt > 0):
        raise TrocarposeError(f"resampling step dt must be a positive number of seconds (e.g. 0.01), got {dt}")
    a, b = np.ceil(t0 / dt - 1e-9), np.floor(t1 / dt + 1e-9)
    return np.arange(a, b + 1) * dt


def _signal(xyz: np.ndarray, kind: str, dt: float) -> np.ndarray:
    """(M,3) resampled positions -> (M,C) signal used for correlation."""
    if kind == "speed":
        v = np.gradient(savgol(xyz, 21, 2), dt, axis=0)
        return np.linalg.norm(v, axis=1)[:, None]
    if kind == "magnitude":
        return np.linalg.norm(xyz, axis=1)[:, None]
    if kind == "position":
        return xyz
    raise ValueError(f"unknown sync signal '{kind}' (speed, magnitude or position)")


def lagged_correlation(sa: np.ndarray, sb: np.ndarray, shifts: np.ndarray) -> np.ndarray:
    """Mean over channels of the Pearson correlation of ``sa`` (Na,C) and ``sb`` (Nb,C) over their
    overlap at each shift s (sample i of a with sample i - s of b), (S,) for ``shifts`` (S,) ints;
    a channel constant over the overlap counts 0.  Every lag at once: the windowed products are
    one cross-correlation (FFT, scipy.signal.fftconvolve) and the window sums cumulative sums,
    O(N log N) where a loop over the lags was O(N^2) (16 s for 2 minutes at 0.01 s)."""
    from scipy.signal import fftconvolve

    sa = np.asarray(sa, float).reshape(len(sa), -1)
    sb = np.asarray(sb, float).reshape(len(sb), -1)
    sa, sb = sa - sa.mean(axis=0), sb - sb.mean(axis=0)  # Pearson is shift-invariant; sums stay small
    na, nb = len(sa), len(sb)
    s = np.asarray(shifts, int)
    i0, i1 = np.maximum(0, s), np.minimum(na, nb + s)
    n = np.maximum(i1 - i0, 0).astype(float)[:, None]
    zero = np.zeros((1, sa.shape[1]))
    Pa, Pa2 = np.vstack([zero, np.cumsum(sa, axis=0)]), np.vstack([zero, np.cumsum(sa**2, axis=0)])
    Pb, Pb2 = np.vstack([zero, np.cumsum(sb, axis=0)]), np.vstack([zero, np.cumsum(sb**2, axis=0)])
    j0, j1 = np.clip(i0 - s, 0, nb), np.clip(i1 - s, 0, nb)
    i0c, i1c = np.clip(i0, 0, na), np.clip(i1, 0, na)
    Sa, Sa2 = Pa[i1c] - Pa[i0c], Pa2[i1c] - Pa2[i0c]
    Sb, Sb2 = Pb[j1] - Pb[j0], Pb2[j1] - Pb2[j0]
    # sum_i sa[i] sb[i - s] = full convolution of sa with sb reversed, at index s + nb - 1
    Sab = np.column_stack([fftconvolve(sa[:, c], sb[::-1, c], mode="full") for c in range(sa.shape[1])])
    Sab = Sab[np.clip(s + nb - 1, 0, na + nb - 2)]
    with np.errstate(invalid="ignore", divide="ignore"):
        n_ = np.where(n > 0, n, 1.0)
        va = np.maximum(Sa2 - Sa**2 / n_, 0.0)
        vb = np.maximum(Sb2 - Sb**2 / n_, 0.0)
        cov = Sab - Sa * Sb / n_
        den = np.sqrt(va * vb)
        # rounding leaves a constant channel a variance of ~1e-13 of its square sum, not 0
        flat = (va <= 1e-12 * np.maximum(Sa2, 1e-300)) | (vb <= 1e-12 * np.maximum(Sb2, 1e-300))
        r = np.where((den > 0) & ~flat, cov / np.where(den > 0, den, 1.0), 0.0)
    return np.where(n[:, 0] > 0, r.mean(axis=1), np.nan)


MIN_SYNC_OVERLAP_S = 5.0  # the clock search's shortest overlap, unless half the shorter stream is less


def window_rms(sig: np.ndarray, i0, i1) -> np.ndarray:
    """RMS about the mean of (N,C) ``sig`` over rows i0:i1, for each window (S,) given by the
    (S,) index arrays, the channels' variances summed; 0 for an empty window."""
    sig = np.asarray(sig, float).reshape(len(sig), -1)
    sig = sig - sig.mean(axis=0)  # keeps the cumulative sums small, as in lagged_correlation
    zero = np.zeros((1, sig.shape[1]))
    P, P2 = np.vstack([zero, np.cumsum(sig, axis=0)]), np.vstack([zero, np.cumsum(sig**2, axis=0)])
    i0 = np.clip(np.asarray(i0, int), 0, len(sig))
    i1 = np.clip(np.asarray(i1, int), 0, len(sig))
    n = np.maximum(i1 - i0, 0).astype(float)[:, None]
    n_ = np.where(n > 0, n, 1.0)
    var = np.maximum((P2[i1] - P2[i0]) / n_ - ((P[i1] - P[i0]) / n_) ** 2, 0.0)
    return np.where(n[:, 0] > 0, np.sqrt(var.sum(axis=1)), 0.0)


def noise_rms(sig: np.ndarray, window: int = 51) -> float:
    """Robust RMS of the noise of an (N,C) signal on the 0.01-s grid: its residual about a
    Savitzky-Golay smoothing over ``window`` samples (0.5 s; motion of the hand is slower), 1.4826
    x the median absolute deviation per channel, channels summed in quadrature; 0 when too short."""
    sig = np.asarray(sig, float).reshape(len(sig), -1)
    if len(sig) < window:
        return 0.0
    r = sig - savgol(sig, window, 2)
    mad = np.median(np.abs(r - np.median(r, axis=0)), axis=0)
    return float(np.sqrt(np.sum((1.4826 * mad) ** 2)))


def overlap_s(a: TimeSeries, b: TimeSeries, offset_s: float) -> float:
    """How long [s] the two streams' finite samples overlap once b's clock is shifted by
    -``offset_s`` onto a's (0 when they do not)."""
    ta, tb = drop_nan(a)[0].t, drop_nan(b)[0].t - offset_s
    if not (len(ta) and len(tb)):
        return 0.0
    return float(max(0.0, min(ta.max(), tb.max()) - max(ta.min(), tb.min())))


def smoothed_for_sync(b: TimeSeries, span_s: float = 0.25) -> TimeSeries:
    """b (sorted, finite) Savitzky-Golay smoothed over ``span_s`` of its samples, for a position
    cost interpolated at another stream's times (:func:`estimate_clock_offset`); unchanged when
    that is under 5 samples."""
    step = float(np.median(np.diff(b.t)))
    window = int(round(span_s / step)) | 1 if step > 0 else 0
    return TimeSeries(b.t, savgol(b.xyz, window, 2), b.extra, b.columns, b.name) if window >= 5 else b


def estimate_clock_offset(
    a: TimeSeries,
    b: TimeSeries,
    signal: str = "speed",
    dt: float = 0.01,
    max_offset_s: float | None = None,
    min_overlap: float = 0.5,
    refine: bool | None = None,
    min_overlap_s: float = MIN_SYNC_OVERLAP_S,
    min_motion: float = 5.0,
) -> tuple[float, float]:
    """Clock offset between two streams of the same motion: (offset_s, peak correlation).

    ``offset_s`` is such that an event at time t on a's clock happens at t + offset_s on b's
    clock (b.t ≈ a.t + offset).  Both streams are resampled to ``dt`` and the lag maximising the
    mean Pearson correlation of ``signal`` over the overlap is taken ("speed": |v| is
    frame-independent, so a and b may be in different frames; "position"/"magnitude": only
    for streams in the same frame), refined to sub-sample precision by a parabola through the
    peak.  ``refine`` (default: signal == "position") then minimises the mean squared position
    difference over the offset (scipy bounded scalar minimisation), for same-frame streams.
    Lags are considered whose overlap spans ``min_overlap`` of the shorter stream or
    ``min_overlap_s``, whichever is less (a camera recording of 20 s against 18 s of tracker
    that share 8 s is synchronised; with the fraction alone its true lag was never tried), and
    over which each stream's positions move (RMS about their mean) at least ``min_motion`` x
    their noise (:func:`noise_rms`): a short stretch of a still stream correlates well with almost
    anything.  (Against the whole stream's motion, the test discarded the true lag of a tracker
    carried 300 mm into and out of the field around the procedure.)  :func:`overlap_s` says how
    long the found overlap is.
    """
    a, na = drop_nan(a)
    b, nb = drop_nan(b)
    a, b = sort_unique(a), sort_unique(b)
    if len(a) < 10 or len(b) < 10:
        raise TrocarposeError(f"too few valid samples to synchronise ({len(a)} and {len(b)})")
    ga = common_grid(a.t[0], a.t[-1], dt)
    gb = common_grid(b.t[0], b.t[-1], dt)
    # common_grid keeps an end that is a multiple of dt up to rounding, which may lie 1e-15 s past
    # the last sample: one NaN there made every lag's correlation NaN
    xa = resample(a, np.clip(ga, a.t[0], a.t[-1]), max_gap_s=np.inf)
    xb = resample(b, np.clip(gb, b.t[0], b.t[-1]), max_gap_s=np.inf)
    sa, sb = _signal(xa, signal, dt), _signal(xb, signal, dt)
    na_, nb_ = len(ga), len(gb)
    need_s = min(min_overlap * (min(na_, nb_) - 1) * dt, min_overlap_s)
    need = max(int(np.floor(need_s / dt + 1e-9)) + 1, 10)  # grid samples
    # Shift s pairs sample i of a with sample j = i - s of b; since ga[i] = ga0 + i dt and
    # gb[j] = gb0 + j dt, the offset gb[j] - ga[i] is (gb0 - ga0) - s dt.
    shifts = np.arange(-(nb_ - need), na_ - need + 1)
    r_all = lagged_correlation(sa, sb, shifts)
    i0, i1 = np.maximum(0, shifts), np.minimum(na_, nb_ + shifts)
    ok = (i1 - i0) >= need
    if max_offset_s is not None:
        ok &= np.abs((gb[0] - ga[0]) - shifts * dt) <= max_offset_s
    if not ok.any():
        raise TrocarposeError(f"streams do not overlap by {need_s:.3g} s anywhere to synchronise (try a larger "
                              "--max-offset or longer recordings)")
    # (on the positions, whatever the signal: a speed's own fast changes would count as its noise)
    ok &= window_rms(xa, i0, i1) >= min_motion * noise_rms(xa)
    ok &= window_rms(xb, i0 - shifts, i1 - shifts) >= min_motion * noise_rms(xb)
    if not ok.any():
        raise TrocarposeError(f"at every lag within --max-offset where the streams overlap by {need_s:.3g} s or more, one "
                              f"of them hardly moves (under {min_motion:g}x its noise): nothing "
                              "to synchronise on; give --offset")
    scores = dict(zip(shifts[ok].tolist(), r_all[ok].tolist()))
    k = int(np.argmax(np.where(ok, r_all, -np.inf)))
    r0, s0 = float(r_all[k]), int(shifts[k])
    frac = 0.0
    if s0 - 1 in scores and s0 + 1 in scores:
        ym, y0, yp = scores[s0 - 1], r0, scores[s0 + 1]
        d = ym - 2 * y0 + yp
        if d < 0:
            frac = float(np.clip(0.5 * (ym - yp) / d, -0.5, 0.5))
    offset = (gb[0] - ga[0]) - (s0 + frac) * dt
    if refine is None:
        refine = signal == "position"
    if refine:
        # in a's own samples, not grid steps: a 30-Hz camera has a third as many samples as the
        # 0.01-s grid, and the refinement used to find none enough; 10 % spare for a's dropouts
        need_a = max(int(0.9 * need_s / float(np.median(np.diff(a.t)))), 10)
        # b is interpolated at a's times, and the noise left after linear interpolation depends
        # on where each time falls between b's samples (least where it lands on one): at the true
        # offset of a 30-Hz and a 40-Hz stream every third frame lands on a sample, which pulled
        # the minimum 3-12 ms off.  Smoothing b over 0.25 s first removes that noise floor.
        cost = position_cost(smoothed_for_sync(b), a.t, a.xyz, need_a)

        # The correlation's peak can sit 0.1 s from the true lag on a short recording (its mean
        # is taken over a different overlap at each lag), so the position error is searched on
        # the dt grid within 0.5 s of it, then refined between the neighbours of its minimum.
        lags = offset + dt * np.arange(-50, 51)
        if max_offset_s is not None:
            lags = lags[np.abs(lags) <= max_offset_s] if np.any(np.abs(lags) <= max_offset_s) else lags
        costs = np.array([cost(x) for x in lags])
        if np.isfinite(costs).any():
            best_lag = float(lags[int(np.argmin(costs))])
            lo, hi = best_lag - dt, best_lag + dt
            if max_offset_s is not None:  # a best lag at the bound must not be refined past it
                lo, hi = max(lo, -max_offset_s), min(hi, max_offset_s)
            offset = refine_lag(cost, best_lag, lo, hi, float(np.nanmin(costs)))
    if max_offset_s is not None:  # the parabola's sub-sample step can also cross it
        offset = float(np.clip(offset, -max_offset_s, max_offset_s))
    return float(offset), float(r0)


def position_cost(b: TimeSeries, t: np.ndarray, xyz: np.ndarray, need: int):
    """cost(offset) [mm²]: the mean squared distance between the positions ``xyz`` (N,3) at times
    ``t`` (N,) and ``b`` (sorted, finite) interpolated at t + offset; inf where b covers fewer
    than ``need`` of them (same-frame streams: the synchronising offset minimises it)."""
    def cost(offset: float) -> float:
        pb = resample(b, t + offset, max_gap_s=np.inf)
        good = np.all(np.isfinite(pb), axis=1)
        if good.sum() < need:
            return np.inf
        return float(np.mean(np.sum((pb[good] - xyz[good]) ** 2, axis=1)))

    return cost


def refine_lag(cost, lag: float, lo: float, hi: float, cost_at_lag: float) -> float:
    """The minimum of ``cost`` in [lo, hi] [s] about a grid search's best ``lag`` (scipy's bounded
    search, to 10 µs), or ``lag`` when it finds nothing lower.  Searched as the step from ``lag``,
    not in absolute offsets: the search's tolerance is relative to |x|, 25 s for a camera in Unix
    time against a tracker counting from 0 (offset -1.7e9 s), where it stopped at its first point."""
    from scipy.optimize import minimize_scalar

    res = minimize_scalar(lambda u: cost(lag + u), bounds=(lo - lag, hi - lag), method="bounded",
                          options={"xatol": 1e-5})
    return lag + float(res.x) if np.isfinite(res.fun) and res.fun <= cost_at_lag else lag


def synchronise(
    a: TimeSeries,
    b: TimeSeries,
    offset_s: float,
    dt: float = 0.01,
    max_gap_s: float = 0.1,
    drift: float = 0.0,
    reference_s: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Both streams on one grid of a's clock: (grid (M,) [s], a_xyz (M,3), b_xyz (M,3)).

    b is put onto a's clock by the linear clock model b.t = a.t + offset_s + drift (a.t -
    reference_s) (:func:`to_clock_of_a`; drift 0: shifted by -offset_s); the grid spans the
    overlap at step ``dt``.
    """
    a, _ = drop_nan(a)
    b, _ = drop_nan(b)
    if len(a) < 2 or len(b) < 2:
        raise TrocarposeError("too few valid samples to resample")
    bt = TimeSeries(to_clock_of_a(b.t, offset_s, drift, reference_s), b.xyz)
    t0, t1 = max(a.t.min(), bt.t.min()), min(a.t.max(), bt.t.max())
    if t1 <= t0:
        raise TrocarposeError(f"streams do not overlap after a clock offset of {offset_s:.3f} s")
    grid = common_grid(t0, t1, dt)
    return grid, resample(a, grid, max_gap_s), resample(bt, grid, max_gap_s)


def to_clock_of_a(t_b: np.ndarray, offset_s: float, drift: float = 0.0, reference_s: float = 0.0) -> np.ndarray:
    """Times (N,) [s] on b's clock -> a's, for b.t = a.t + offset_s + drift (a.t - reference_s):
    b's clock runs at (1 + drift) x a's and is offset_s ahead at a's time reference_s.  (Taken
    about a reference rather than 0: a camera stamped in epoch time, 1.7e9 s, would otherwise
    report a 200-ppm drift as an offset of 3.4e5 s.)  Drift 0 is exactly t_b - offset_s."""
    t_b = np.asarray(t_b, float)
    if not drift:
        return t_b - offset_s
    return reference_s + (t_b - offset_s - reference_s) / (1.0 + drift)


# Clock drift (t_b = (1 + d) t_a + offset): the offset is measured in consecutive windows along the
# recording, as windowed cross-correlation follows a changing lag (Boker, Xu, Rotondo & King,
# Psychological Methods 7(3):338-355, 2002), and a straight line is fitted to those offsets by least
# squares, the slope's standard error from their scatter (Press et al., Numerical Recipes, 3rd ed.,
# §15.2); one pass of outlier rejection drops a window matched at a wrong lag.
MIN_DRIFT_SPAN_S = 60.0  # a shorter overlap is not searched for a drift (100 ppm: 6 ms over it)
MIN_DRIFT_WINDOW_S = 10.0  # each window's offset needs some seconds of motion to be found to a ms
MAX_DRIFT_WINDOWS = 20
MIN_DRIFT_WINDOWS = 5  # windows left after the checks, for the line and its scatter
MAX_DRIFT_SIGMA_PPM = 100.0  # a drift less well determined than this is not applied
DRIFT_SEARCH_PPM = 2000.0  # each window searches the offsets such a drift would reach, about the offset found


def window_clock_offsets(
    a: TimeSeries,
    b: TimeSeries,
    offset_s: float,
    window_s: float,
    search_s: float,
    dt: float = 0.01,
    min_motion: float = 5.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """b's clock offset against a's in consecutive windows of ``window_s`` [s] of a's clock over
    their overlap at ``offset_s``: (t_mid (K,) [s, a's clock], offset (K,) [s], ok (K,) bool).

    Each window's offset minimises the mean squared position difference [mm²] of a's samples
    and b's (smoothed over 0.25 s, :func:`smoothed_for_sync`) interpolated at a.t + offset: on
    the ``dt`` grid within ``search_s`` of ``offset_s``, then bounded between the minimum's
    neighbours.  Same-frame streams only.  A window is not ok when either stream's positions in
    it move (RMS about their mean) less than ``min_motion`` x its noise (:func:`noise_rms`), when
    b covers under 90 % of its samples, or when the minimum lies at the search's edge."""
    a, b = sort_unique(drop_nan(a)[0]), sort_unique(drop_nan(b)[0])
    t0 = max(a.t[0], b.t[0] - offset_s)
    t1 = min(a.t[-1], b.t[-1] - offset_s)
    k = int(np.floor((t1 - t0) / window_s + 1e-9)) if t1 > t0 else 0
    bs = smoothed_for_sync(b)
    noise = []
    for s in (a, b):  # on the dt grid, as the offset search measures it
        g = common_grid(s.t[0], s.t[-1], dt)
        noise.append(noise_rms(resample(s, np.clip(g, s.t[0], s.t[-1]), max_gap_s=np.inf)))
    lags = offset_s + dt * np.arange(-int(np.ceil(search_s / dt)), int(np.ceil(search_s / dt)) + 1)
    mids, offs, ok = np.full(k, np.nan), np.full(k, np.nan), np.zeros(k, bool)
    for w in range(k):
        lo, hi = t0 + w * window_s, t0 + (w + 1) * window_s
        mids[w] = 0.5 * (lo + hi)
        aw = a.subset((a.t >= lo) & (a.t < hi))
        bw = b.xyz[(b.t >= lo + offset_s) & (b.t < hi + offset_s)]
        if len(aw) < 10 or len(bw) < 10:
            continue
        moves = [np.sqrt(x.var(axis=0).sum()) >= min_motion * n for x, n in ((aw.xyz, noise[0]), (bw, noise[1]))]
        if not all(moves):
            continue
        need = int(np.ceil(0.9 * len(aw)))
        # b's rows this window can reach: interpolating in all of b at every lag took 50 s for 10 minutes
        reach = bs.subset((bs.t >= lo + lags[0] - 1.0) & (bs.t <= hi + lags[-1] + 1.0))
        cost = position_cost(reach, aw.t, aw.xyz, need)

        costs = np.array([cost(x) for x in lags])
        if not np.isfinite(costs).any():
            continue
        j = int(np.argmin(costs))
        if j in (0, len(lags) - 1):  # the minimum may lie beyond the search: not found
            continue
        offs[w] = refine_lag(cost, float(lags[j]), float(lags[j]) - dt, float(lags[j]) + dt, float(costs[j]))
        ok[w] = True
    return mids, offs, ok


def fit_clock_line(t: np.ndarray, offset: np.ndarray, reference_s: float = 0.0,
                   reject: float = 3.5, floor_s: float = 5e-4) -> tuple[float, float, float, np.ndarray]:
    """Least-squares line offset(t) = offset_ref + drift (t - reference_s) through the windows'
    offsets (K,) [s] at times t (K,) [s]: (drift [s/s], offset_ref [s], drift's standard error
    [s/s] from the residuals' scatter, used (K,) bool).  One pass drops the windows whose residual
    exceeds ``reject`` x the residuals' robust spread (1.4826 MAD, at least ``floor_s``) and fits
    again.  Needs 3 points; the standard error is inf with 3 or fewer used."""
    t, offset = np.asarray(t, float), np.asarray(offset, float)
    used = np.isfinite(t) & np.isfinite(offset)

    def line(m):
        x = t[m] - reference_s
        A = np.column_stack([x, np.ones_like(x)])
        (d, c), *_ = np.linalg.lstsq(A, offset[m], rcond=None)
        return float(d), float(c)

    if used.sum() < 3:
        raise ValueError("a clock line needs 3 windows")
    d, c = line(used)
    r = offset - (c + d * (t - reference_s))
    spread = max(1.4826 * float(np.median(np.abs(r[used] - np.median(r[used])))), floor_s)
    keep = used & (np.abs(r) <= reject * spread)
    if 3 <= keep.sum() < used.sum():
        used = keep
        d, c = line(used)
    n = int(used.sum())
    x = t[used] - reference_s
    r = offset[used] - (c + d * x)
    sxx = float(np.sum((x - x.mean()) ** 2))
    sigma = float(np.sqrt(np.sum(r**2) / (n - 2) / sxx)) if n > 3 and sxx > 0 else np.inf
    return d, c, sigma, used


def estimate_clock_drift(
    a: TimeSeries,
    b: TimeSeries,
    offset_s: float,
    dt: float = 0.01,
    min_span_s: float = MIN_DRIFT_SPAN_S,
    min_motion: float = 5.0,
) -> dict:
    """The linear clock model b.t = a.t + offset + drift (a.t - reference) of two same-frame
    streams of one motion, from the constant ``offset_s`` found by :func:`estimate_clock_offset`.

    Returns a dict: ``drift`` [s/s] and its standard error ``sigma`` (None when not estimated),
    ``offset_s`` [s] (b's clock minus a's at a's time ``reference_s``: a's first sample), the
    windows ``used`` and ``windows`` (total), their ``window_s`` [s], and ``reason``, a phrase
    saying why no drift was estimated (None when one was) with ``why`` ("short", "still": no
    window moves, "few": too few do, or "scatter"), and ``span_s``, the overlap [s].  Windows of ``window_s`` =
    max(MIN_DRIFT_WINDOW_S, span / MAX_DRIFT_WINDOWS) along the overlap each give an offset
    (:func:`window_clock_offsets`), and a line through them (:func:`fit_clock_line`) the drift;
    an overlap under ``min_span_s``, fewer than MIN_DRIFT_WINDOWS windows with motion, or a
    standard error over MAX_DRIFT_SIGMA_PPM leave the drift unestimated."""
    a, b = sort_unique(drop_nan(a)[0]), sort_unique(drop_nan(b)[0])
    ref = float(a.t[0])
    out = {"drift": None, "sigma": None, "offset_s": float(offset_s), "reference_s": ref, "used": 0, "windows": 0,
           "window_s": None, "reason": None, "why": None}
    span = overlap_s(a, b, offset_s)
    out["span_s"] = float(span)
    if span < min_span_s:
        out["reason"] = f"the streams share {span:.3g} s, under the {min_span_s:g} s it needs"
        out["why"] = "short"
        return out
    window_s = max(MIN_DRIFT_WINDOW_S, span / MAX_DRIFT_WINDOWS)
    search_s = max(0.2, DRIFT_SEARCH_PPM * 1e-6 * span)
    mids, offs, ok = window_clock_offsets(a, b, offset_s, window_s, search_s, dt=dt, min_motion=min_motion)
    out.update(windows=int(len(ok)), window_s=float(window_s))
    if ok.sum() < MIN_DRIFT_WINDOWS:
        out["reason"] = (f"only {int(ok.sum())} of its {len(ok)} {window_s:.3g}-s windows move enough to time "
                         f"(under {min_motion:g}x the noise), {MIN_DRIFT_WINDOWS} needed")
        out["used"] = int(ok.sum())
        out["why"] = "still" if not ok.any() else "few"  # a still stream has no timing error to fear
        return out
    d, c, sigma, used = fit_clock_line(mids[ok], offs[ok], ref)
    out["used"] = int(used.sum())
    if not (sigma * 1e6 <= MAX_DRIFT_SIGMA_PPM):
        out["reason"] = (f"its {out['used']} windows' offsets scatter too much to tell one "
                         f"(±{sigma * 1e6:.3g} ppm, over {MAX_DRIFT_SIGMA_PPM:g})")
        out["why"] = "scatter"
        return out
    out.update(drift=float(d), sigma=float(sigma), offset_s=float(c))
    return out
