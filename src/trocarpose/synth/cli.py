"""``trocarpose synth``: write a synthetic BOP dataset (with COCO labels) of rendered trocars."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..cli.options import BAG_CAMERA_HELP, RENDER_PX, SEED, bounded


def register(subparsers) -> None:
    from .workers import default_workers

    p = subparsers.add_parser(
        "synth",
        help="render a synthetic BOP + COCO dataset of trocars",
        description="Render a synthetic trocar dataset in BOP layout (DIR/models, DIR/camera.json, "
        "DIR/<split>/000000/{rgb,mask,mask_visib}, scene_*.json) with COCO detection labels "
        "(DIR/<split>/coco.json). Deterministic: the same arguments give the same bytes, whatever --workers.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="dataset folder")
    p.add_argument("--count", required=True, type=bounded(int, 1, 10_000_000), metavar="N", help="number of images")
    p.add_argument("--seed", type=SEED, default=0, metavar="S", help="random seed")
    p.add_argument("--max-trocars", type=bounded(int, 0, 99), default=3, metavar="K", help="at most K trocars per image (0..K, a few images with none)")
    p.add_argument("--tool-fraction", type=float, default=0.5, metavar="F",
                   help="fraction of images with an instrument through a trocar")
    p.add_argument("--width", type=RENDER_PX, default=None, help="image width [px] (default 1280, or the --camera's)")
    p.add_argument("--height", type=RENDER_PX, default=None, help="image height [px] (default 960, or the --camera's)")
    p.add_argument("--camera", type=Path, default=None, metavar="CAM",
                   help="camera file (OpenCV/ROS YAML, JSON, camera_calibration.json, " + BAG_CAMERA_HELP + "); with --width/--height "
                   "its intrinsics are scaled to that size (same aspect ratio). Images are rendered "
                   "without lens distortion (camera.json then has zero distortion) unless --distort. "
                   "Default: 1280x960, f=1075 px")
    p.add_argument("--distort", action="store_true",
                   help="render through the --camera's lens distortion: the images look as that camera "
                   "captures them and camera.json keeps the distortion (to test how inference copes with "
                   "a real lens; training wants the undistorted default)")
    p.add_argument("--backgrounds", type=Path, default=None, metavar="IMGDIR",
                   help="folder of background photos mixed with the procedural ones")
    p.add_argument("--split", default="train", help="split folder name")
    p.add_argument("--workers", type=bounded(int, 1, 64), default=min(default_workers(), 64), metavar="W", help="parallel processes")
    p.add_argument("--cad", type=Path, default=None, help="trocar CAD model (STL/OBJ/PLY, mm) instead of the 23G hub")
    p.add_argument("--cad-scale", type=float, default=1.0, help="scale of --cad (1000 for a model in metres)")
    p.add_argument("--contact-sheet", type=Path, default=None, metavar="PNG",
                   help="also write a contact sheet of the result (grid with boxes, axes and zoomed insets)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing split folder not made by synth (a synth one is always replaced)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run, out_is_folder=True)


def resolve_camera(camera_path: Path | None, width: int | None, height: int | None, distort: bool = False):
    """The rendering camera: the file's (scaled to --width/--height if given) or the default;
    without its lens distortion unless ``distort``."""
    from ..camera import Camera, load_camera
    from ..errors import TrocarposeError

    for name, v in (("--width", width), ("--height", height)):
        if v is not None and v < 32:
            raise TrocarposeError(f"{name}: must be >= 32 px, got {v}")
    if distort and camera_path is None:
        raise TrocarposeError("--distort: needs a --camera file with lens distortion (the default camera has none)")
    if camera_path is None:
        w = width or (round(height * 4 / 3) if height else 1280)
        h = height or (round(w * 3 / 4))
        return Camera.default(w, h)
    cam = load_camera(camera_path)
    if distort and not cam.has_distortion:
        raise TrocarposeError(f"--distort: {camera_path} has no lens distortion (all coefficients are 0)")
    if not distort:
        cam = cam.undistorted()
    if width is None and height is None:
        return cam
    w = width or round(height * cam.width / cam.height)
    h = height or round(width * cam.height / cam.width)
    if (w, h) == (cam.width, cam.height):
        return cam
    if abs(w / h - cam.width / cam.height) > 0.01 * cam.width / cam.height:
        raise TrocarposeError(
            f"{camera_path}: calibrated for {cam.width}x{cam.height}; --width/--height {w}x{h} has another "
            "aspect ratio, scaling would distort the intrinsics (omit them or keep the ratio)")
    return cam.scaled(w, h)


def _same_camera_file(path: Path, camera) -> bool:
    """Whether ``path`` already holds the camera.json synth would write for ``camera`` (another
    split of the same dataset, made with its own camera file)."""
    import json

    from ..datasets.bop import bop_camera_dict
    from ..datasets.jsonio import dumps

    try:
        return json.loads(path.read_text()) == json.loads(dumps(bop_camera_dict(camera)))
    except (OSError, ValueError):
        return False


def _check_inputs_survive(args, camera) -> None:
    """Refuse, before anything is written, a run that would destroy one of its own inputs: synth
    writes OUT/camera.json (the scaled, maybe undistorted camera), replaces OUT/<split>/ whole,
    and writes the contact sheet where it is told."""
    from ..errors import TrocarposeError

    out = Path(args.out).resolve()
    split_dir = out / args.split
    inputs = [(flag, Path(v)) for flag, v in (("--camera", args.camera), ("--cad", args.cad),
                                              ("--backgrounds", args.backgrounds)) if v]
    for flag, p in inputs:
        r = p.resolve()
        if r == out / "camera.json" and not _same_camera_file(r, camera):
            raise TrocarposeError(f"{flag} {p}: synth writes the dataset's own camera.json there (another camera: "
                                  "scaled or undistorted); keep your file elsewhere")
        if out / "models" in r.parents:
            raise TrocarposeError(f"{flag} {p}: lies in {out / 'models'}, where synth writes the dataset's model; "
                                  "keep it elsewhere")
        if r == split_dir or split_dir in r.parents:
            where = "is" if r == split_dir else "lies in"
            raise TrocarposeError(f"{flag} {p}: {where} the split folder {split_dir}, which synth replaces; keep it "
                                  "elsewhere")
        if flag == "--backgrounds" and r in split_dir.parents:
            raise TrocarposeError(f"--out {args.out}: its split folder {split_dir} lies in --backgrounds {p}: its "
                                  "images would become backgrounds; write the dataset elsewhere")
    if args.contact_sheet is not None:
        sheet = Path(args.contact_sheet).resolve()
        for flag, p in inputs:
            r = p.resolve()
            if sheet == r or r in sheet.parents:
                raise TrocarposeError(f"--contact-sheet {args.contact_sheet}: would be written "
                                      f"{'over' if sheet == r else 'into'} {flag} {p}; write it elsewhere")


def run(args) -> int:
    from .generator import SynthConfig, generate

    import math

    from ..errors import TrocarposeError

    if not (math.isfinite(args.cad_scale) and args.cad_scale > 0):
        raise TrocarposeError(f"--cad-scale: must be a positive number (1000 for a model in metres), got {args.cad_scale}")
    if args.contact_sheet is not None and Path(args.contact_sheet).suffix.lower() not in (".png", ".jpg", ".jpeg"):
        raise TrocarposeError(f"--contact-sheet {args.contact_sheet}: give a .png or .jpg file name")
    cam = resolve_camera(args.camera, args.width, args.height, args.distort)
    _check_inputs_survive(args, cam)
    cfg = SynthConfig(out=args.out, count=args.count, seed=args.seed, camera=cam, split=args.split,
                      max_trocars=args.max_trocars, tool_fraction=args.tool_fraction,
                      backgrounds=args.backgrounds, workers=args.workers, cad=args.cad, cad_scale=args.cad_scale)
    report = generate(cfg, progress=not args.no_progress, overwrite=args.overwrite)
    print(f"wrote {args.out} ({args.split}): {report.summary()} with {min(args.workers, max(1, args.count))} worker(s)")
    if args.contact_sheet is not None:
        from .contact_sheet import make_contact_sheet

        path = make_contact_sheet(args.out, args.contact_sheet, n=12, split=args.split)
        print(f"contact sheet: {path}")
    return 0
