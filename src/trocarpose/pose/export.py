"""Export a pose run to ONNX + JSON config + embedded codebook (so inference needs no torch).

Files written for ``OUT.onnx`` (e.g. ``pose.onnx``): ``OUT.json`` (crop size, context,
normalisation, codebook settings, calibration) and ``OUT_codebook.npz`` (codebook entries, their
MLP embeddings computed here, the neighbour table and the model's silhouette profile for the
geometric refinement).
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import numpy as np

from ..errors import TrocarposeError
from ..models import check_finite_weights, export_onnx
from .translation import PARTLY_VISIBLE, VISIBLE_FLOOR, visible_fraction

PARITY_TOL = 1e-4
# The visibility power of the position sigma: searched on this grid, fitted only when validation
# holds this many partly visible crops.
VISIBILITY_POWERS = tuple(np.arange(0.0, 4.01, 0.25))
MIN_PARTLY = 20


def codebook_path_for(onnx_path: str | Path) -> Path:
    p = Path(onnx_path)
    return p.with_name(p.stem + "_codebook.npz")


def _model_profile(cfg: dict) -> np.ndarray:
    """Silhouette profile (k,2) of the trained object from the first training (else validation)
    dataset that still has its models/ folder (training sets may be deleted after a run)."""
    from .refine import revolution_profile

    # The dataset root may be a parent of the folder given (a split or scene folder).
    roots = [r for d in [*cfg.get("data", []), *(cfg.get("val") or [])]
             for r in [Path(d), *list(Path(d).resolve().parents)[:2]]]
    for d in roots:
        for folder in ("models", "models_eval", "models_cad"):
            p = Path(d) / folder / "obj_000001.ply"
            if p.is_file():
                import trimesh

                mesh = trimesh.load(p, force="mesh", process=False)
                return revolution_profile(np.asarray(mesh.vertices))
    print("export: no models/obj_000001.ply found in the training or validation data: no geometric refinement "
          "(and no --recrop)",
          file=sys.stderr)
    return np.zeros((0, 2))


def calibrate_position_sigma(d_err: np.ndarray, spread: np.ndarray, visible: np.ndarray) -> dict:
    """Factors that turn the spread of (δx, δy, δz) over the test-time views into 1-sigma errors.

    d_err, spread: (N, 3) |error| and view spread of the network's (δx, δy, δz) on validation
    crops; visible: (N,) the network's visible fraction of each hub (:func:`visible_fraction`).
    sigma = k x spread x max(visible, VISIBLE_FLOOR)^-p: k (``k_dxy`` pooled over δx and δy,
    ``k_dz`` for δz) makes sigma cover 68 % of the errors, and the power p (``visibility_power``)
    is the one at which the partly visible hubs (visible < PARTLY_VISIBLE) are covered as often
    as the others.  Why p: the views of a hub half hidden by an instrument agree with each other
    while all being wrong (the hidden part is not in any of them), so the spread alone covered
    12-43 % of their depth errors.  Fewer than MIN_PARTLY crops under PARTLY_VISIBLE leave p = 0.
    """
    d_err, spread, visible = (np.asarray(a, dtype=float) for a in (d_err, spread, visible))

    def fit(p):
        s = spread * np.maximum(visible, VISIBLE_FLOOR)[:, None] ** -p
        k_xy = float(np.quantile((d_err[:, :2] / s[:, :2]).ravel(), 0.68))
        k_z = float(np.quantile(d_err[:, 2] / s[:, 2], 0.68))
        covered = d_err <= s * np.array([k_xy, k_xy, k_z])
        return k_xy, k_z, covered

    low = visible < PARTLY_VISIBLE
    best_p = 0.0
    if int(low.sum()) >= MIN_PARTLY and int((~low).sum()) >= MIN_PARTLY:
        covered = {p: fit(p)[2] for p in VISIBILITY_POWERS}
        gaps = {p: abs(float(c[low].mean()) - float(c[~low].mean())) for p, c in covered.items()}
        best_p = min(gaps, key=lambda p: (round(gaps[p], 3), p))  # ties: the smaller correction
    k_xy, k_z, covered = fit(best_p)
    return {"k_dxy": k_xy, "k_dz": k_z, "visibility_power": float(best_p),
            "coverage_partly_visible": float(covered[low].mean()) if low.any() else None,
            "coverage_visible": float(covered[~low].mean()) if (~low).any() else None,
            "n_partly_visible": int(low.sum())}


def _calibrate(net, cfg: dict, entries, emb, neighbors, rundir: Path, profile: np.ndarray | None = None,
               tta: str | None = None) -> dict | None:
    """Choose, on the run's validation data, how the axis is read out and the uncertainty scale.

    Read-outs compared by mean axis error: the codebook alone; the codebook restricted to the k
    entries nearest the auxiliary regressed axis (coarse-to-fine, k in 32/128/512); the regressed
    axis alone; each at refinement temperatures 0.005-0.04 and with each test-time augmentation
    (:mod:`trocarpose.pose.tta`: none, flip4, d4).  Uncertainty: the factor c for which c x
    (top-k similarity-weighted angular spread) covers 68 % of the true axis errors (≈ 1 sigma).
    Without validation data the training defaults are kept (None).  ``tta``: ship this test-time
    augmentation (the best read-out under it) instead of the cheapest one within 2 % of the best.
    """
    import torch

    from ..geometry import roll_error_deg, rotation_error_deg
    from ..geometry.symmetry import nearest_truth, symmetry_from_info
    from .allocentric import allo_to_ego_axis
    from .codebook import CodebookMatcher
    from .data import CropCache, PoseCropDataset, build_cache
    from .train import _readings, nearest_axis_error_deg
    from .tta import MODES, augment_batch, combine_similarities, matcher_maps, modes_for, unmap_axes, unmap_deltas_each, unmap_masks

    if not cfg.get("val"):
        return None
    rel = [v for v in cfg["val"] if not Path(v).is_absolute()]
    if rel:  # runs before session 21 stored the paths as typed
        print(f"export: {rundir / 'config.json'} names its validation data by a relative path ({rel[0]}): read "
              f"from {Path.cwd()}, so run export from where the run was trained", file=sys.stderr)
    cache = CropCache([build_cache(v, cfg.get("val_split"), rundir / "cache", cfg.get("min_visib", 0.3), progress=False,
                                   obj_id=cfg.get("obj_id"))
                       for v in cfg["val"]])
    ds = PoseCropDataset(cache, cfg["crop_size"], cfg["context"], cfg["min_side"], train=False, dz0=cfg["dz0"],
                         anchor_mm=cfg.get("position_anchor_mm"))
    xs, rays, axes, boxes, Ks, sizes, ts, dts, Rs = [], [], [], [], [], [], [], [], []
    loader = torch.utils.data.DataLoader(ds, batch_size=128, shuffle=False)
    for b in loader:
        xs.append(b["x"].numpy())
        for k, lst in (("ray", rays), ("axis_ego", axes), ("box", boxes), ("K", Ks), ("size", sizes), ("t", ts),
                       ("delta", dts), ("R", Rs)):
            lst.append(b[k].numpy())
    xs, rays, axes, boxes, Ks, sizes, ts, dts, Rs = (np.concatenate(v) for v in (xs, rays, axes, boxes, Ks, sizes, ts,
                                                                                 dts, Rs))
    Rs = Rs.reshape(-1, 3, 3).astype(float)  # allocentric, as the so3 codebook's entries
    spacing = cfg.get("codebook_spacing_measured")  # measured once at training: an so3 book takes seconds
    sym = symmetry_from_info(cfg.get("symmetry"), f"{rundir / 'config.json'}: symmetry")
    base = CodebookMatcher(cfg["codebook"], entries, emb, neighbors, spacing_deg=spacing, symmetry=sym)

    def outputs(mode: str):
        """Per-sample codebook similarities, regressed axis, full mask, delta and its spread over
        the TTA views under a TTA mode."""
        vs = MODES[mode]
        maps = matcher_maps(base, vs) if len(vs) > 1 else None
        sims, regs, masks, deltas, spreads, visible = [], [], [], [], [], []
        for i0 in range(0, len(xs), 128):
            x = xs[i0:i0 + 128]
            nb = len(x)
            with torch.no_grad():
                o = [t.numpy() for t in net(torch.from_numpy(augment_batch(x, vs)))]
            pm = 1.0 / (1.0 + np.exp(-o[0].astype(float)))
            for i in range(nb):
                e = base.similarities(o[1][i::nb])
                sims.append(combine_similarities(e, maps) if maps is not None else e[0])
                regs.append(unmap_axes(o[3][i::nb].astype(float), vs))
                both = unmap_masks(pm[i::nb], vs)
                masks.append(both[1])
                visible.append(visible_fraction(both[0], both[1]))
                each = unmap_deltas_each(o[2][i::nb], vs)
                deltas.append(each.mean(axis=0))
                spreads.append(each.std(axis=0))
        return sims, np.asarray(regs), masks, np.asarray(deltas), np.asarray(spreads), np.asarray(visible)

    readings = _readings(sym, cfg["codebook"])

    def axis_err(axis_allo, ray, a, R_allo):
        """The axis error against the nearest axis the object looks the same with."""
        return nearest_axis_error_deg(allo_to_ego_axis(axis_allo, ray), a, R_allo, ray, readings)

    results, per_mode, rolls = {}, {}, {}
    modes = modes_for(cfg["codebook"])  # so3: no mirrored views (a chiral object has no mirror image)
    for mode in modes:
        sims, regs, masks, deltas, _, _ = per_mode[mode] = outputs(mode)
        reg_err = np.array([axis_err(r, ry, a, Rt) for r, ry, a, Rt in zip(regs, rays, axes, Rs)])
        for T in (0.005, 0.01, 0.02, 0.04):
            m = CodebookMatcher(cfg["codebook"], entries, emb, neighbors, refine_temperature=T, spacing_deg=spacing,
                                symmetry=sym)
            for k in (0, 32, 128, 512):
                err, spread, rot_err, roll_err, roll_spread = [], [], [], [], []
                for sv, r, ry, a, Rt in zip(sims, regs, rays, axes, Rs):
                    cand = m.candidates_near(r, k) if k else None
                    mt = m.match_similarities(sv, cand)
                    o = mt.orientation if cfg["codebook"] == "s2" else mt.orientation[:, 2]
                    err.append(axis_err(o, ry, a, Rt))
                    spread.append(mt.spread_deg)
                    if cfg["codebook"] == "so3":
                        Rg = nearest_truth(Rt, np.zeros(3), sym, rotation=mt.orientation)[0]  # as eval chooses
                        rot_err.append(float(rotation_error_deg(Rg, mt.orientation)))
                        roll_err.append(float(roll_error_deg(Rg, mt.orientation)))
                        roll_spread.append(mt.roll_spread_deg)
                err, spread = np.asarray(err), np.asarray(spread)
                if roll_err:
                    rolls[("codebook" if k == 0 else "restricted", k, T, mode)] = (np.asarray(roll_err),
                                                                                   np.asarray(roll_spread))
                # chosen on the error of what the mode reads out: the axis for s2, the whole rotation
                # for so3 (an axis-only choice favoured read-outs 20° off in roll)
                chosen = np.asarray(rot_err) if rot_err else err
                results[("codebook" if k == 0 else "restricted", k, T, mode)] = (chosen, spread, err)
            if cfg["codebook"] == "s2":  # a regressed axis alone gives no full rotation for so3
                results[("regression", 0, T, mode)] = (reg_err, spread, reg_err)
    # Prefer the cheaper augmentation unless the richer one lowers the mean error by >= 2 %.
    cost = {m: len(MODES[m]) for m in modes}
    best_of = {mode: min((k for k in results if k[3] == mode), key=lambda k: results[k][0].mean()) for mode in modes}
    overall = min(results[k][0].mean() for k in best_of.values())
    mode = tta or min((m for m in modes if results[best_of[m]][0].mean() <= 1.02 * overall), key=cost.get)
    best = best_of[mode]
    _, spread, err = results[best]  # the axis uncertainty is calibrated on the axis error
    sims, regs, masks, deltas, _, _ = per_mode[best[3]]
    # Systematic offsets of (δx, δy, δz) on validation (median residual; δz is a log depth, so its
    # bias is a relative depth error): removed at inference like a calibration offset.
    delta_bias = np.median(deltas - dts.astype(float), axis=0)
    deltas = deltas - delta_bias
    # Position uncertainty per multi-view TTA mode: the factor k for which k x (spread of δ over
    # the views) covers 68 % of the δ errors, pooled over δx and δy and separate for δz (the same
    # rule as the axis uncertainty; translation_sigma then carries it into millimetres).
    position_unc = {}
    for m_name, (_, _, _, d_m, sd_m, vis_m) in per_mode.items():
        if len(MODES[m_name]) < 2:
            continue
        d_err = np.abs(d_m - delta_bias - dts)  # the shipped mode's offset, as at inference
        position_unc[m_name] = calibrate_position_sigma(d_err, np.maximum(sd_m, 1e-6), vis_m)
    # Is the silhouette refinement worth it with this network's masks?  Compare the mean
    # Euclidean translation error without it and with 3 / 5 DoF.
    refine_choice = {"enabled": False, "dof": 5, "val_trans_err_mm": {}}
    # (not for a part that turns over, whose network finds its middle: the silhouette is fitted at
    # the origin of one reading, and which one the codebook picks is not the listed pose's)
    if profile is not None and len(profile) and cfg["codebook"] == "s2" and not cfg.get("position_anchor_mm"):
        from ..camera import Camera
        from .crop import CropBox
        from .refine import refine_silhouette, ring_points
        from .translation import decode_translation

        ring = ring_points(profile)
        m = CodebookMatcher(cfg["codebook"], entries, emb, neighbors, refine_temperature=best[2], spacing_deg=spacing,
                            symmetry=sym)
        errs = {"none": [], 3: [], 5: []}
        for i in range(len(sims)):
            cam = Camera(K=Ks[i].reshape(3, 3), width=int(sizes[i][0]), height=int(sizes[i][1]))
            box = CropBox(*(float(v) for v in boxes[i]), cfg["crop_size"])
            t = decode_translation(deltas[i], cam, box, cfg["dz0"])
            cand = m.candidates_near(regs[i], best[1]) if best[1] else None
            a = allo_to_ego_axis(m.match_similarities(sims[i], cand).orientation, rays[i])
            errs["none"].append(np.linalg.norm(t - ts[i]))
            for dof in (3, 5):
                r = refine_silhouette(masks[i], box.camera(cam).K, ring, t, a, dof)
                errs[dof].append(np.linalg.norm(r.t - ts[i]))
        means = {str(k): float(np.mean(v)) for k, v in errs.items()}
        dof = 3 if means["3"] <= means["5"] else 5
        refine_choice = {"enabled": bool(means[str(dof)] < means["none"]), "dof": dof, "val_trans_err_mm": means}
    # The re-crop's box: the extent of the projected silhouette at the true pose against the data's
    # amodal boxes (median log ratio of the long sides), so that the second pass's crop is cut as
    # the network was trained to expect.
    box_log_scale = 0.0
    if profile is not None and len(profile) and cfg["codebook"] == "s2":
        from ..camera import Camera
        from .refine import ring_points, silhouette_box

        ring = ring_points(profile)
        bb = ds.c.arrays["bbox"]
        ratios = []
        for i in range(len(ts)):
            cam = Camera(K=Ks[i].reshape(3, 3), width=int(sizes[i][0]), height=int(sizes[i][1]))
            sb = silhouette_box(ring, ts[i].astype(float), axes[i].astype(float), cam)
            ratios.append(np.log(max(float(bb[i][2]), float(bb[i][3]), 1.0) / max(sb[2], sb[3])))
        box_log_scale = float(np.median(ratios))
    return {"axis_mode": best[0], "axis_knn": best[1], "refine_temperature": best[2], "tta": best[3],
            "box_log_scale": box_log_scale,
            "delta_bias": [float(v) for v in delta_bias],
            "position_uncertainty": position_unc,
            "refine": refine_choice,
            "uncertainty_scale": float(np.quantile(err / np.maximum(spread, 1e-3), 0.68)), "n_val": int(len(sims)),
            # so3: the roll's own factor, by the same rule, on the chosen read-out's roll errors
            **({"roll_uncertainty_scale": float(np.quantile(rolls[best][0] / np.maximum(rolls[best][1], 1e-3), 0.68))}
               if best in rolls else {}),
            "val_axis_mean_deg": {f"{k[0]}/k={k[1]}/T={k[2]}/tta={k[3]}": float(v[2].mean())
                                  for k, v in results.items()},
            **({"val_rotation_mean_deg": {f"{k[0]}/k={k[1]}/T={k[2]}/tta={k[3]}": float(v[0].mean())
                                          for k, v in results.items()}} if cfg["codebook"] == "so3" else {})}


def export_pose(rundir: str | Path, out_onnx: str | Path, checkpoint: str | Path | None = None,
                tta: str | None = None, recrop: bool = False) -> Path:
    """Write OUT.onnx (+ .json, _codebook.npz) from RUNDIR/best.pt (else last.pt); check ORT parity.

    ``tta``: the test-time augmentation to ship ("none", "flip4", "d4", "rot4"; an so3 run takes
    "none" or "rot4"; default: chosen on the run's validation data, the cheapest within 2 % of the
    best mean axis error).  ``recrop``: ship
    the estimator's second, re-centred pass switched on (it needs a position-uncertainty
    calibration, i.e. validation data, a multi-view TTA and the model's profile).
    """
    from .tta import MODES

    if tta is not None and tta not in MODES:
        raise TrocarposeError(f"--tta {tta!r}: choose from {', '.join(MODES)}")
    import onnxruntime as ort
    import torch

    from .network import CodebookMLP, PoseNet
    from .train import _codebook

    from ..detect.export import load_checkpoint

    rundir = Path(rundir)
    checkpoint, ckpt = load_checkpoint(rundir, checkpoint, "pose")
    cfg = ckpt["config"]
    if tta is not None:
        from .tta import check_mode

        try:
            check_mode(tta, cfg["codebook"])
        except ValueError as exc:
            raise TrocarposeError(f"--tta {tta}: {exc}") from None
    n = cfg["crop_size"]
    check_finite_weights(torch, ckpt["model"], checkpoint)
    net = PoseNet(tuple(cfg["widths"]), cfg["emb_dim"], crop_size=n)
    net.load_state_dict(ckpt["model"])
    net.eval()
    mlp = CodebookMLP(3 if cfg["codebook"] == "s2" else 6, cfg["emb_dim"])
    mlp.load_state_dict(ckpt["codebook_mlp"])
    mlp.eval()

    out = Path(out_onnx)
    out.parent.mkdir(parents=True, exist_ok=True)
    g = torch.Generator().manual_seed(0)
    dummy = torch.randn(2, 5, n, n, generator=g)
    export_onnx(torch, net, (dummy,), out, input_names=["input"],
                output_names=["mask_logits", "embedding", "delta", "axis"],
                dynamic_axes={"input": {0: "batch"}, "mask_logits": {0: "batch"}, "embedding": {0: "batch"},
                              "delta": {0: "batch"}, "axis": {0: "batch"}})
    # Parity: PyTorch vs ONNX Runtime on random inputs of two batch sizes.
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    worst = 0.0
    for bsz in (1, 3):
        x = torch.randn(bsz, 5, n, n, generator=g)
        with torch.no_grad():
            ref = [t.numpy() for t in net(x)]
        got = sess.run(None, {"input": x.numpy()})
        worst = max(worst, max(float(np.abs(a - b).max()) for a, b in zip(ref, got)))
    if worst > PARITY_TOL:
        raise TrocarposeError(f"{out}: ONNX Runtime differs from PyTorch by {worst:.2e} (> {PARITY_TOL:g})")

    entries, code_inputs, neighbors = _codebook(cfg)
    with torch.no_grad():
        emb = mlp(torch.as_tensor(code_inputs, dtype=torch.float32)).numpy()
    profile = _model_profile(cfg)
    calib = _calibrate(net, cfg, entries, emb, neighbors, rundir, profile, tta)
    if calib is None:
        print(f"export: note: {rundir} has no validation data to calibrate on (trained without --val), so the model "
              f"ships uncalibrated: tta {tta or 'none'}, no position uncertainty, no --recrop; train with --val DIR "
              "for those", file=sys.stderr)
    if recrop and not (calib and calib["position_uncertainty"].get(calib["tta"]) and len(profile)
                       and cfg["codebook"] == "s2" and not cfg.get("position_anchor_mm")):
        raise TrocarposeError(f"{rundir}: --recrop needs validation data, a multi-view --tta (flip4 or d4), "
                              "an S2 codebook and the model's profile (models/obj_000001.ply), of a part that does "
                              "not turn over")
    cb_path = codebook_path_for(out)
    np.savez_compressed(cb_path, entries=entries.astype(np.float32), embeddings=emb.astype(np.float32),
                        neighbors=neighbors.astype(np.int32), profile=profile.astype(np.float64))
    hist = ckpt.get("history", [])
    last = hist[-1] if hist else {}
    config = {
        "kind": "pose",
        "onnx": out.name,
        "codebook_file": cb_path.name,
        "onnx_sha256": hashlib.sha256(out.read_bytes()).hexdigest(),
        "inputs": {"input": ["batch", 5, n, n]},
        "outputs": {"mask_logits": ["batch", 2, n, n], "embedding": ["batch", cfg["emb_dim"]], "delta": ["batch", 3],
                    "axis": ["batch", 3]},
        "crop_size": n,
        "context": cfg["context"],
        "min_side": cfg["min_side"],
        "channel_order": cfg.get("channel_order", "BGR"),
        "mean": cfg.get("mean", 0.5),
        "std": cfg.get("std", 0.25),
        "positional_encoding": "normalised camera coordinates ((u-cx)/fx, (v-cy)/fy) of each crop pixel",
        "mask_channels": ["visible", "full"],
        "dz0": cfg["dz0"],
        "temperature": cfg.get("temperature", 0.07),
        "codebook": cfg["codebook"],
        # the object's symmetry the run learnt (models_info.json's keys): a stream keeps one reading of it
        **({"symmetry": cfg["symmetry"]} if "symmetry" in cfg else {}),
        # where its positions are learnt (geometry.symmetry.anchor_point), for a part that turns over
        **({"position_anchor_mm": cfg["position_anchor_mm"]} if cfg.get("position_anchor_mm") else {}),
        "codebook_size": int(len(entries)),
        "codebook_cap_deg": cfg["codebook_cap_deg"],
        "codebook_pole": cfg["pole"],
        "codebook_spacing_deg": cfg["codebook_spacing_measured"],
        "refine_temperature": calib["refine_temperature"] if calib else cfg.get("refine_temperature", 0.02),
        "spread_temperature": 0.05,
        "uncertainty_scale": calib["uncertainty_scale"] if calib else float(ckpt.get("uncertainty_scale", 1.0)),
        **({"roll_uncertainty_scale": calib["roll_uncertainty_scale"]} if calib and "roll_uncertainty_scale" in calib else {}),
        "axis_mode": calib["axis_mode"] if calib else "codebook",
        "axis_knn": calib["axis_knn"] if calib else 0,
        "tta": calib["tta"] if calib else (tta or "none"),
        "delta_bias": calib["delta_bias"] if calib else [0.0, 0.0, 0.0],
        "recrop": {"enabled": bool(recrop), "box_log_scale": calib["box_log_scale"] if calib else 0.0},
        "position_uncertainty": calib["position_uncertainty"] if calib else {},
        "calibration": calib,
        "knn_default": 256,
        # Refinement on by default unless validation showed it does not lower the translation error.
        # (never for a part that turns over: the silhouette would be fitted at one reading's origin)
        "refine": {"enabled": bool(len(profile)) and not cfg.get("position_anchor_mm")
                   and (calib is None or calib["refine"]["enabled"] or not calib["refine"]["val_trans_err_mm"]),
                   "dof": calib["refine"]["dof"] if calib else 5, "max_iter": 8, "max_shift_px": 4.0},
        "trained_epochs": int(ckpt["epoch"]) + 1,
        "checkpoint": checkpoint.name,
        "val_at_checkpoint": {k: v for k, v in last.items() if k.startswith("val_")},
        "parity_max_abs_diff": worst,
    }
    out.with_suffix(".json").write_text(json.dumps(config, indent=2) + "\n")
    return out
