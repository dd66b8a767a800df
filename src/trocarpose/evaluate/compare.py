"""``trocarpose compare``: is B better than A on the same data?  A paired bootstrap over images.

Two ``trocarpose eval`` folders of the same dataset and split are compared trocar by trocar: the
pose figures over the trocars both found (so a detector that finds more hard trocars is not
penalised for it), the recall over all counted ground truth, the precision over all predictions
(per_image.csv; evaluations made before it have no precision row).  Each difference B - A gets a 95 %
interval from the image bootstrap of :mod:`trocarpose.evaluate.bootstrap`, resampling the same
images for both (the pairing removes most of the between-trocar spread).  A difference whose
interval excludes 0 is called better or worse; otherwise "no clear difference".  Below
MIN_IMAGES_FOR_VERDICT images no verdict is given: a percentile bootstrap over a handful of images
is far too narrow.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from ..errors import TrocarposeError
from .bootstrap import LEVEL, N_RESAMPLES, per_image_sums, pose_figure_values, ratio_ci, resample_weights

# (key, label, format, True when higher is better)
FIGURES = [
    ("detection_recall", "detection recall", ".4f", True),
    ("detection_precision", "detection precision", ".4f", True),
    ("axis_mean_deg", "axis error mean [deg]", ".3f", False),
    ("acc_lt_5deg", "axis < 5 deg", ".4f", True),
    ("acc_lt_10deg", "axis < 10 deg", ".4f", True),
    ("x_abs_mean_mm", "|x| mean [mm]", ".3f", False),
    ("y_abs_mean_mm", "|y| mean [mm]", ".3f", False),
    ("z_abs_mean_mm", "|z| mean [mm]", ".3f", False),
    ("euclid_mean_mm", "Euclidean mean [mm]", ".3f", False),
]


HIGHER_IS_BETTER = {key: higher for key, _, _, higher in FIGURES}
POSE_COLUMNS = ("axis_err_deg", "dx_mm", "dy_mm", "dz_mm")


def parse_row(r: dict) -> tuple[tuple[int, int, int], list[float] | None]:
    """(scene_id, im_id, gt_id) and (axis error [deg], dx, dy, dz [mm]) of a per_sample.csv row; the
    pose is None where the row has none (not found, --detect-only) or a non-finite one (as metrics.json
    leaves those out).  Raises ValueError on a cell that is not a number."""
    key = (int(r["scene_id"]), int(r["im_id"]), int(r["gt_id"]))
    cells = [r[k] for k in POSE_COLUMNS]
    if any(c in ("", None) for c in cells):
        return key, None
    pose = [float(c) for c in cells]
    return key, pose if np.all(np.isfinite(pose)) else None


def read_per_image(folder: Path) -> dict | None:
    """{(scene_id, im_id): (n_counted, n_pred, n_tp)} from per_image.csv (None: an eval written
    before it existed)."""
    path = Path(folder) / "per_image.csv"
    if not path.is_file():
        return None
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
        return {(int(r["scene_id"]), int(r["im_id"])): (int(r["n_counted"]), int(r["n_pred"]), int(r["n_tp"]))
                for r in rows}
    except (UnicodeDecodeError, csv.Error, KeyError, TypeError, ValueError) as exc:
        raise TrocarposeError(f"{path}: not a per_image.csv written by eval ({exc})") from None


def read_eval(folder: str | Path) -> tuple[dict, list[dict]]:
    """details.json and per_sample.csv rows of a ``trocarpose eval`` output folder (every row checked)."""
    from ..datasets.jsonio import load_json

    folder = Path(folder)
    if not folder.is_dir():
        raise TrocarposeError(f"{folder}: eval folder not found")
    for name in ("details.json", "per_sample.csv"):
        if not (folder / name).is_file():
            raise TrocarposeError(f"{folder}: no {name} (not a 'trocarpose eval' output folder?)")
    details = load_json(folder / "details.json", "eval details")
    if not isinstance(details, dict):
        raise TrocarposeError(f"{folder / 'details.json'}: expected a JSON object, got {type(details).__name__}")
    path = folder / "per_sample.csv"
    try:
        with open(path, newline="") as f:
            text = f.read()
        rows = list(csv.DictReader(text.splitlines()))
    except (UnicodeDecodeError, csv.Error) as exc:
        raise TrocarposeError(f"{path}: not a readable CSV file ({exc})") from None
    if text and not text.endswith(("\n", "\r")):  # eval ends every row with a newline: a cut copy
        raise TrocarposeError(f"{path}: the file ends in the middle of a row (cut short?)")
    need = {"scene_id", "im_id", "gt_id", "counted", "detected", *POSE_COLUMNS}
    if rows and not need <= set(rows[0]):
        raise TrocarposeError(f"{path}: lacks columns {sorted(need - set(rows[0]))}")
    for line, r in enumerate(rows, start=2):  # line 1 is the header
        try:
            parse_row(r)
        except (TypeError, ValueError):
            raise TrocarposeError(f"{path}, line {line}: not a number in scene_id/im_id/gt_id or the error columns") from None
    metrics = load_json(folder / "metrics.json", "eval metrics") if (folder / "metrics.json").is_file() else {}
    n_gt = metrics.get("n_gt") if isinstance(metrics, dict) else None
    n_counted = sum(r.get("counted") == "True" for r in rows)
    if isinstance(n_gt, int) and n_counted != n_gt:  # else a cut file reads as "another dataset" later
        raise TrocarposeError(f"{path}: {n_counted} counted trocars, but metrics.json says {n_gt} (cut short or edited?)")
    return details, rows


MIN_IMAGES_FOR_VERDICT = 30  # below, a percentile bootstrap is too narrow: a verdict is mostly noise


# Cells of the bootstrap weights (resamples x images, drawn as int64, kept as float64: 0.8 GB)
MAX_WEIGHT_CELLS = 50_000_000


def paired_comparison(rows_a: list[dict], rows_b: list[dict], n_resamples: int = N_RESAMPLES,
                      level: float = LEVEL, seed: int = 0, pose: bool = True,
                      images_a: dict | None = None, images_b: dict | None = None) -> dict:
    """Figures of A and B and the interval of B - A per figure (see the module docstring).

    rows_*: per_sample.csv rows of two evaluations of the same ground truth; ``pose``: False when
    either evaluation ran --detect-only (recall only); images_*: per_image.csv of each (the
    precision, and every image, also those without a counted trocar).  Each verdict is for its
    figure alone (no correction for testing several figures at once), and there is none below
    MIN_IMAGES_FOR_VERDICT images (with 1-10 images, no real difference was called real in 10-100 %
    of trials, at 20 in 6 %).  Returns
    {"n_images", "n_counted", "n_common_matched", "figures": {key: {"a", "b", "diff", "ci",
    "verdict"}}}; pose figures are over the trocars matched in both.
    """
    # key -> (found, pose or None), counted ground truth only
    ka = {k: (r["detected"] == "True", p) for r in rows_a if r["counted"] == "True" for k, p in [parse_row(r)]}
    kb = {k: (r["detected"] == "True", p) for r in rows_b if r["counted"] == "True" for k, p in [parse_row(r)]}
    if set(ka) != set(kb):
        raise TrocarposeError(f"the two evaluations count different ground truth ({len(ka)} vs {len(kb)} trocars, "
                              f"{len(set(ka) ^ set(kb))} not in both): not the same dataset, split, --min-visib "
                              "or --max-images")
    if not ka:
        raise TrocarposeError("no counted ground truth to compare")
    keys = sorted(ka)
    with_images = images_a is not None and images_b is not None
    if with_images and set(images_a) != set(images_b):
        raise TrocarposeError(f"the two evaluations cover different images ({len(images_a)} vs {len(images_b)})")
    images = sorted(set(images_a) | {k[:2] for k in keys}) if with_images else sorted({k[:2] for k in keys})
    img = {k: i for i, k in enumerate(images)}
    n = len(images)
    if n_resamples > N_RESAMPLES and n_resamples * n > MAX_WEIGHT_CELLS:  # dense (resamples, images): a MemoryError
        raise TrocarposeError(f"--resamples {n_resamples}: too many for {n} images (at most "
                              f"{MAX_WEIGHT_CELLS // n} here; the default 2000 already settles a 95 % interval)")
    w = resample_weights(n, n_resamples, seed)
    idx = np.array([img[k[:2]] for k in keys])
    det_a = np.array([ka[k][0] for k in keys])
    det_b = np.array([kb[k][0] for k in keys])
    gt = per_image_sums(idx, np.ones(len(keys)), n)
    figs: dict[str, dict] = {}

    def put(key, a, b, num_diff, den, ci=None):
        ci = ratio_ci(num_diff, den, w, level) if ci is None else ci
        verdict = "no clear difference"
        if n < MIN_IMAGES_FOR_VERDICT:
            verdict = f"too few images for a verdict ({n} < {MIN_IMAGES_FOR_VERDICT})"
        elif ci is not None and (ci[0] > 0 or ci[1] < 0):
            verdict = "B better" if (ci[0] > 0) == HIGHER_IS_BETTER[key] else "B worse"
        figs[key] = {"a": a, "b": b, "diff": None if a is None or b is None else b - a, "ci": ci, "verdict": verdict}

    put("detection_recall", float(det_a.mean()), float(det_b.mean()),
        per_image_sums(idx, det_b.astype(float) - det_a.astype(float), n), gt)
    if with_images:  # a ratio of sums each: both drawn with the same images, their difference's interval
        pred_a, tp_a, pred_b, tp_b = (np.array([src[im][j] for im in images], float)
                                      for src, j in ((images_a, 1), (images_a, 2), (images_b, 1), (images_b, 2)))
        if pred_a.sum() > 0 and pred_b.sum() > 0:
            da, db = w @ pred_a, w @ pred_b
            ok = (da > 0) & (db > 0)
            ci = None
            if ok.sum() >= 0.5 * len(w):
                diff = (w[ok] @ tp_b) / db[ok] - (w[ok] @ tp_a) / da[ok]
                q = 0.5 * (1.0 - level)
                ci = [float(v) for v in np.quantile(diff, [q, 1.0 - q])]
            put("detection_precision", float(tp_a.sum() / pred_a.sum()), float(tp_b.sum() / pred_b.sum()), None, None,
                ci=ci)
    # pose figures over the trocars both found with a (finite) pose; none for a --detect-only evaluation
    both = det_a & det_b & np.array([pose and ka[k][1] is not None and kb[k][1] is not None for k in keys])
    common = [k for k, m in zip(keys, both) if m]
    axis_a = axis_b = np.zeros(0)
    if common:
        pa = np.array([ka[k][1] for k in common])
        pb = np.array([kb[k][1] for k in common])
        va, vb = pose_figure_values(pa[:, 0], pa[:, 1:]), pose_figure_values(pb[:, 0], pb[:, 1:])
        axis_a, axis_b = pa[:, 0], pb[:, 0]
        ci_idx = idx[both]
        den = per_image_sums(ci_idx, np.ones(len(common)), n)
        for key in va:
            put(key, float(va[key].mean()), float(vb[key].mean()), per_image_sums(ci_idx, vb[key] - va[key], n), den)
    return {"n_images": n, "n_counted": len(keys), "n_common_matched": len(common), "pose_figures": bool(pose),
            "level": level, "n_resamples": n_resamples, "unit": "image", "figures": figs,
            "axis_err_deg": {"a": axis_a.tolist(), "b": axis_b.tolist()}}


def _short(name: str, width: int = 70) -> str:
    return name if len(name) <= width else name[: width // 2 - 2] + " ... " + name[-(width // 2 - 3):]


def plot_comparison(result: dict, path: Path, names: tuple[str, str] = ("A", "B")) -> None:
    """Per-trocar axis errors of A against B (log-log), and every figure's relative change with its interval."""
    from .plots import _plt

    plt = _plt()
    fig, ax = plt.subplots(1, 2, figsize=(12, 4.6))
    a = np.maximum(np.asarray(result["axis_err_deg"]["a"], float), 0.05)
    b = np.maximum(np.asarray(result["axis_err_deg"]["b"], float), 0.05)
    if len(a):
        hi = max(float(a.max()), float(b.max()), 10.0) * 1.3
        ax[0].loglog(a, b, ".", ms=3, alpha=0.6)
        ax[0].plot([0.05, hi], [0.05, hi], "k-", lw=0.7)
        ax[0].set_xlim(0.05, hi)
        ax[0].set_ylim(0.05, hi)
        ax[0].set_title(f"axis error per trocar ({len(a)} matched in both)\nbelow the line: B better")
    else:  # e.g. one of the two a detection-only run
        from .plots import _say_empty

        _say_empty(ax[0], "no axis errors in both\n(a detection-only eval, or no trocar matched by both)")
    ax[0].set_xlabel("A axis error [deg]")
    ax[0].set_ylabel("B axis error [deg]")
    labels = []
    for key, label, _, _ in FIGURES:  # each change in % of A's value (a figure at 0 has no such scale)
        f = result["figures"].get(key)
        if f is None or f["ci"] is None or not f["a"]:
            continue
        s = 100.0 / abs(f["a"])
        colour = {"B better": "tab:green", "B worse": "tab:red"}.get(f["verdict"], "tab:grey")
        # an interval of zero width ends a rounding error beyond its point: never a negative bar
        ax[1].errorbar(f["diff"] * s, len(labels), xerr=[[max(0.0, (f["diff"] - f["ci"][0]) * s)],
                                                         [max(0.0, (f["ci"][1] - f["diff"]) * s)]],
                       fmt="o", color=colour, capsize=3)
        labels.append(label)
    ax[1].axvline(0, color="k", lw=0.7)
    ax[1].set_yticks(np.arange(len(labels)), labels)
    ax[1].invert_yaxis()
    ax[1].set_xlabel(f"B - A, % of A ({int(100 * result['level'])} % interval)")
    ax[1].set_title("green: B better, red: B worse\ngrey: no clear difference")
    # the folders named once, shortened, as "A" and "B" in the panels: long run names overran them
    fig.suptitle("\n".join(f"{k}: {_short(n)}" for k, n in zip("AB", names)), fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def compare_evals(a: str | Path, b: str | Path, out: str | Path | None = None, n_resamples: int = N_RESAMPLES,
                  seed: int = 0) -> dict:
    """Compare two ``trocarpose eval`` folders; writes OUT/compare.json and compare.png if ``out``."""
    if n_resamples < 100:
        raise TrocarposeError(f"--resamples: at least 100 for a 95 % interval, got {n_resamples}")
    if seed < 0:
        raise TrocarposeError(f"--seed: must be >= 0, got {seed}")
    if Path(a).resolve() == Path(b).resolve():
        raise TrocarposeError(f"{a}: given as both A and B; compare two evaluations (e.g. before and after a change)")
    da, ra = read_eval(a)
    db, rb = read_eval(b)
    ia, ib = read_per_image(Path(a)), read_per_image(Path(b))
    for name, d in ((a, da), (b, db)):
        if d.get("interrupted"):  # it counts a part of the ground truth only
            how = d.get("stopped_by") or "interrupted"
            raise TrocarposeError(f"{name}: that evaluation was {how} after {d.get('n_images')} of "
                                  f"{d.get('n_images_in_split')} images; run it to the end to compare")
    fa, fb = da.get("dataset_fingerprint"), db.get("dataset_fingerprint")
    # the same data wherever it lies (a copy), not the same path holding other images
    for k in (("split", "dataset_fingerprint") if fa and fb else ("dataset", "split")):
        if da.get(k) != db.get(k):
            what = "the dataset's files differ" if k == "dataset_fingerprint" else f"{k}: {da.get(k)!r} vs {db.get(k)!r}"
            raise TrocarposeError(f"{a} and {b} evaluated different data ({what})")
    pose = not (da.get("detect_only") or db.get("detect_only"))
    res = paired_comparison(ra, rb, n_resamples, seed=seed, pose=pose, images_a=ia, images_b=ib)
    res = {"a": str(a), "b": str(b), "dataset": da.get("dataset"), "split": da.get("split"),
           "models": {"a": da.get("models"), "b": db.get("models")}, **res}
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "compare.json").write_text(json.dumps({k: v for k, v in res.items() if k != "axis_err_deg"}, indent=2) + "\n")
        from ..io.images import shown_name

        plot_comparison(res, out / "compare.png", (shown_name(a), shown_name(b)))
    return res


def format_comparison(res: dict) -> list[str]:
    """The table ``trocarpose compare`` prints."""
    lines = [f"A = {res['a']}", f"B = {res['b']}",
             f"{res['n_images']} images, {res['n_counted']} counted trocars, {res['n_common_matched']} matched by both "
             f"(pose figures over those); {int(100 * res['level'])} % intervals of B - A, bootstrap over images",
             f"{'figure':24s} {'A':>9s} {'B':>9s} {'B - A':>9s}  {'interval':>22s}  verdict"]
    if not res.get("pose_figures", True):
        lines.insert(3, "pose figures: n/a (an evaluation ran --detect-only)")
    elif res["n_common_matched"] == 0:
        lines.insert(3, "pose figures: n/a (no trocar has a pose in both evaluations)")
    for key, label, spec, _ in FIGURES:
        f = res["figures"].get(key)
        if f is None:
            continue
        ci = "n/a" if f["ci"] is None else f"[{f['ci'][0]:+{spec}}, {f['ci'][1]:+{spec}}]"
        lines.append(f"{label:24s} {f['a']:9{spec}} {f['b']:9{spec}} {f['diff']:+9{spec}}  {ci:>22s}  {f['verdict']}")
    return lines


def run_compare(args) -> int:
    """The ``trocarpose compare`` handler."""
    import sys

    res = compare_evals(args.a, args.b, args.out, args.resamples, args.seed)
    for line in format_comparison(res):
        print(line)
    if args.out:
        print(f"wrote {Path(args.out) / 'compare.json'} and compare.png", file=sys.stderr)
    return 0
