"""Evaluation plots in the style of the Colibri5 paper's Figs. 7-9 (matplotlib, Agg backend)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def check_plot_path(path, flag: str = "--plot") -> None:
    """Refuse, before the work, a plot path matplotlib cannot write (it fails only at the end, with
    a traceback, after the command's main output)."""
    from ..errors import TrocarposeError

    _plt()
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    import shutil

    # pgf is listed but needs a LaTeX install to write: without one it failed at the very end
    formats = sorted(f for f in FigureCanvasAgg.get_supported_filetypes() if f != "pgf" or shutil.which("xelatex"))
    suffix = Path(path).suffix.lower()
    if suffix.lstrip(".") not in formats:
        raise TrocarposeError(f"{flag} {path}: a plot is written as {', '.join('.' + f for f in formats)}, not "
                              f"{suffix or 'a name without a suffix'}")


def _say_empty(axes, text: str) -> None:
    """An empty panel says why it is empty, rather than showing bare axes a reader must puzzle over."""
    for a in np.ravel(axes):
        a.text(0.5, 0.5, text, transform=a.transAxes, ha="center", va="center", color="0.35")


def plot_axis_error(axis_deg: np.ndarray, path: Path, title: str = "", empty: str = "no matched trocars") -> None:
    """Fig. 7: axis error per sample and its histogram, with the 5° / 10° lines.  ``empty``: what
    the panels say when there is no error to plot (e.g. a detection-only run)."""
    plt = _plt()
    e = np.asarray(axis_deg, float)
    e = e[np.isfinite(e)]
    fig, ax = plt.subplots(1, 2, figsize=(11, 3.8))
    ax[0].plot(np.arange(len(e)), e, ".", ms=3)
    for v, c in ((5, "tab:orange"), (10, "tab:red")):
        ax[0].axhline(v, color=c, lw=0.8, ls="--", label=f"{v}°")
        ax[1].axvline(v, color=c, lw=0.8, ls="--")
    ax[0].set_xlabel("sample")
    ax[0].set_ylabel("axis error [deg]")
    ax[0].legend(loc="upper right")
    if len(e):
        ax[0].set_title(f"mean {e.mean():.2f}° ± {e.std():.2f}°, median {np.median(e):.2f}°")
        top = max(15.0, float(np.percentile(e, 99.5)))
        ax[1].hist(e, bins=np.linspace(0, top, 50), color="tab:blue")
        beyond = e[e > top]
        if len(beyond):  # the worst errors are what a reader looks for: named, not dropped
            ax[1].text(0.98, 0.95, f"{len(beyond)} beyond {top:.0f}° (max {beyond.max():.1f}°)",
                       transform=ax[1].transAxes, ha="right", va="top", fontsize=8)
    else:
        _say_empty(ax, empty)
    ax[1].set_xlabel("axis error [deg]")
    ax[1].set_ylabel("count")
    fig.suptitle(title or "axis error")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_translation_error(t_signed: np.ndarray, path: Path, title: str = "", empty: str = "no matched trocars") -> None:
    """Fig. 8: signed translation error per camera axis (per sample, and histograms); ``empty`` as
    in :func:`plot_axis_error`."""
    plt = _plt()
    t = np.asarray(t_signed, float).reshape(-1, 3)
    t = t[np.all(np.isfinite(t), axis=1)]
    fig, ax = plt.subplots(2, 3, figsize=(12, 6))
    for i, k in enumerate("xyz"):
        ax[0, i].plot(np.arange(len(t)), t[:, i], ".", ms=3, color=f"C{i}")
        ax[0, i].axhline(0, color="k", lw=0.6)
        ax[0, i].set_xlabel("sample")
        ax[0, i].set_ylabel(f"{k} error [mm]")
        if len(t):
            ax[0, i].set_title(f"{k}: mean |e| {np.abs(t[:, i]).mean():.2f} mm, bias {t[:, i].mean():+.2f} mm")
            lim = max(float(np.percentile(np.abs(t[:, i]), 99)), 0.5)
            inside = t[np.abs(t[:, i]) <= lim, i]
            ax[1, i].hist(inside, bins=np.linspace(-lim, lim, 51), color=f"C{i}")
            out_n = len(t) - len(inside)
            if out_n:  # not piled into the edge bins, where they would look like errors of lim
                ax[1, i].text(0.98, 0.95, f"{out_n} beyond ±{lim:.1f} mm (max |e| {np.abs(t[:, i]).max():.1f})",
                              transform=ax[1, i].transAxes, ha="right", va="top", fontsize=8)
        ax[1, i].set_xlabel(f"{k} error (estimate - truth) [mm]")
    if not len(t):  # once, over the six narrow panels: in each it overran its neighbours
        fig.text(0.5, 0.5, empty, ha="center", va="center", color="0.35",
                 bbox={"facecolor": "white", "edgecolor": "0.7"})
    fig.suptitle(title or "translation error (camera frame)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_timing(ms: dict[str, np.ndarray], path: Path, title: str = "") -> None:
    """Fig. 9: time per stage and per image."""
    plt = _plt()
    fig, ax = plt.subplots(1, 2, figsize=(11, 3.8))
    names = list(ms)
    means = [float(np.mean(ms[n])) if len(ms[n]) else 0.0 for n in names]
    ax[0].bar(names, means, color=[f"C{i}" for i in range(len(names))])
    for i, m in enumerate(means):
        ax[0].text(i, m, f"{m:.1f} ms", ha="center", va="bottom")
    ax[0].set_ylabel("mean time per image [ms]")
    for i, n in enumerate(names):
        ax[1].plot(np.asarray(ms[n]), ".", ms=3, label=n, color=f"C{i}")
    ax[1].set_xlabel("image")
    ax[1].set_ylabel("time [ms]")
    ax[1].legend()
    fig.suptitle(title or "time per stage")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_position_uncertainty(t_signed: np.ndarray, sigma: np.ndarray, path: Path, title: str = "") -> bool:
    """|error| against the reported 1-sigma per camera axis (log-log), with the 1- and 2-sigma lines:
    a calibrated uncertainty puts 68 % / 95 % of the points below them.  False (nothing written)
    when no sample has a finite sigma."""
    from .metrics import finite_error_sigma

    e, s = finite_error_sigma(t_signed, sigma)
    if not len(e):
        return False
    e = np.maximum(e, 1e-3)  # exact hits still show on the log axis
    plt = _plt()
    fig, ax = plt.subplots(1, 3, figsize=(12, 4))
    for i, k in enumerate("xyz"):
        ax[i].loglog(s[:, i], e[:, i], ".", ms=3, color=f"C{i}", alpha=0.6)
        lo, hi = float(min(s[:, i].min(), e[:, i].min())), float(max(s[:, i].max(), e[:, i].max()))
        g = np.array([lo, hi])
        ax[i].plot(g, g, "k-", lw=0.8, label="1 sigma")
        ax[i].plot(g, 2 * g, "k--", lw=0.8, label="2 sigma")
        ax[i].set_xlabel(f"reported sigma {k} [mm]")
        ax[i].set_ylabel(f"|{k} error| [mm]")
        ax[i].set_title(f"{k}: {np.mean(e[:, i] <= s[:, i]):.0%} within 1 sigma, {np.mean(e[:, i] <= 2 * s[:, i]):.0%} within 2")
        ax[i].legend(loc="upper left", fontsize=8)
    fig.suptitle(title or "position uncertainty: error against reported sigma (calibrated: 68 % / 95 % below the lines)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return True


def plot_errors_by_condition(groups: dict[str, tuple[np.ndarray, list[tuple[float, float]]]],
                             axis_deg: np.ndarray, t_signed: np.ndarray, path: Path, title: str = "",
                             empty: str = "no matched trocars") -> None:
    """Axis error and |z| error of matched trocars as box plots per bin of a ground-truth condition.

    groups: name -> (values (M,), bins [(lo, hi), ...]), one column each (e.g. the
    visible fraction and the depth); axis_deg (M,) [deg]; t_signed (M,3) [mm].  Boxes: quartiles,
    whiskers 5-95 %, circles the errors beyond them (a bin of a few trocars has all of its worst
    beyond: hidden, they would leave a mean dot floating above the box), dots the mean; n under
    each box.  The key is always in the title, whatever ``title`` a caller gives.
    """
    from .metrics import bin_masks

    plt = _plt()
    e = np.asarray(axis_deg, float).reshape(-1)
    z = np.abs(np.asarray(t_signed, float).reshape(-1, 3)[:, 2])
    fig, ax = plt.subplots(2, len(groups), figsize=(5.5 * len(groups), 6.5), squeeze=False)
    for j, (name, (vals, bins)) in enumerate(groups.items()):
        sel = bin_masks(vals, bins)
        labels = [(f"{lo:g}-{hi:g}" if np.isfinite(hi) else f">= {lo:g}") + f"\nn={int(m.sum())}"
                  for (lo, hi), m in zip(bins, sel)]
        for i, (y, ylab) in enumerate(((e, "axis error [deg]"), (z, "|z| error [mm]"))):
            data = [y[m] if m.any() else np.array([np.nan]) for m in sel]
            ax[i, j].boxplot(data, whis=(5, 95), showfliers=True, showmeans=True,
                             flierprops={"marker": "o", "markersize": 2.5, "markeredgecolor": "0.4", "alpha": 0.6},
                             meanprops={"marker": "o", "markerfacecolor": "tab:red", "markeredgecolor": "tab:red", "markersize": 4})
            ax[i, j].set_xticks(range(1, len(bins) + 1), labels)
            ax[i, j].set_ylabel(ylab)
            ax[i, j].set_ylim(bottom=0)
            if i == 0:
                ax[i, j].axhline(5, color="tab:orange", lw=0.8, ls="--")
                ax[i, j].set_title(f"by {name}")
            else:
                ax[i, j].set_xlabel(name)
    if not len(e):
        _say_empty(ax, empty)
    fig.suptitle((title or "pose errors by condition") + "\n(box: quartiles, orange line: median, whiskers: 5-95 %, "
                 "circles: beyond them, red dot: mean, dashed: 5°)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
