"""Subcommands ``calibrate``, ``board-pose`` and ``annotate`` (real-data annotation, Algorithm 1)."""

from __future__ import annotations

import sys
from pathlib import Path

from ..cli.options import BAG_CAMERA_HELP, POSITIVE, bounded
from ..errors import TrocarposeError, stop_word

BOARD_HELP = (
    "board SPEC: checkerboard:COLSxROWS:SQUARE_MM (inner corners) | "
    "charuco:COLSxROWS:SQUARE_MM:MARKER_MM:DICT | aruco-grid:COLSxROWS:DICT:MARKER_MM:GAP_MM[:skip=IDS|center] | "
    "colibri5 (= aruco-grid:8x8:DICT_7X7_1000:9.62:2.03:skip=center, the public dataset's board)"
)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "calibrate",
        help="calibrate a camera from board images (writes OpenCV YAML)",
        description="Calibrate a camera from images of a board (Zhang's method, cv2.calibrateCamera). "
        "Prints the RMS and per-view reprojection errors and the intrinsics' standard deviations, "
        "and warns when the views are too alike to pin down the focal length. With --from-camera, "
        "writes an existing calibration instead (a ROS bag's CameraInfo, or another camera file format).",
    )
    p.add_argument("images", nargs="*", type=Path, help="board images or folders of them")
    p.add_argument("--board", help=BOARD_HELP + " (required unless --from-camera)")
    p.add_argument("--from-camera", metavar="CAM", default=None,
                   help="no calibration: write this camera to --out (a camera file " + BAG_CAMERA_HELP + ")")
    p.add_argument("--out", required=True, type=Path, help="camera file to write (OpenCV YAML; .json for plain JSON)")
    p.add_argument("--fix-aspect", action="store_true", help="keep fx = fy (square pixels)")
    p.add_argument("--zero-distortion", action="store_true", help="fix k1, k2, k3, p1, p2 = 0")
    p.add_argument("--fix-k3", action="store_true", help="fix k3 = 0 (when k2 and k3 over-fit; see the warnings)")
    p.add_argument("--fix-principal-point", action="store_true", help="keep the principal point at the image centre")
    p.add_argument("--report", type=Path, help="also write the full calibration report (JSON)")
    p.add_argument("--plot", type=Path, default=None, metavar="PNG",
                   help="per-view errors, board coverage of the sensor and the lens model "
                        "(default: OUT's name + _calibration.png; 'none' for no plot)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_calibrate, outputs_not_read=("plot",))  # its plot is left out of the views

    p = subparsers.add_parser(
        "board-pose",
        help="board pose T_camera<-board in each image (JSON)",
        description="Detect the board in each image and estimate its pose (IPPE, then Levenberg-Marquardt, "
        "with sub-pixel corners and outlier rejection). Writes a JSON list, one entry per image: "
        '{"image", "ok", "reason" (when not ok), "n_markers", "R", "t_mm", "rvec", "reproj_rms_px"}; '
        "the board frame is OpenCV's (origin at the outer corner of marker 0, z into the board).",
    )
    p.add_argument("images", nargs="+", type=Path, help="images or folders of them")
    p.add_argument("--camera", required=True, type=Path, help="camera file (trocarpose calibrate output, ROS or JSON) " + BAG_CAMERA_HELP)
    p.add_argument("--board", required=True, help=BOARD_HELP)
    p.add_argument("--out", required=True, type=Path, help="POSES.json to write")
    p.add_argument("--min-markers", type=int, default=1, help="fewest markers for a pose (default 1)")
    p.add_argument("--max-reproj-px", type=float, default=1.0,
                   help="a pose whose board corners reproject with a larger RMS [px] is reported with ok false "
                        "(default 1.0, as annotate)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_board_pose)

    p = subparsers.add_parser(
        "annotate",
        help="annotate real images with trocar poses (Algorithm 1) -> BOP + COCO",
        description="Algorithm 1: the trocar pose in a reference image by PnP from clicked keypoints, "
        "carried to every image through the board: T_cam<-trocar = T_cam<-board . T_board<-trocar. "
        "Writes a BOP dataset (one scene per session), COCO labels, QA overlays (BOPDIR/qa/) and "
        "BOPDIR/annotation_report.json listing the images left out and why.",
    )
    p.add_argument("images_dir", nargs="?", type=Path, help="folder of one session's images")
    p.add_argument("--camera", required=True, type=Path, help="calibrated camera file " + BAG_CAMERA_HELP)
    p.add_argument("--board", required=True, help=BOARD_HELP)
    p.add_argument("--reference", help="the reference image (a name in IMAGES_DIR or a path)")
    p.add_argument("--correspondences", type=Path, help='POINTS.json: {"points": [{"name": ..., "uv": [u, v]}, ...]}')
    p.add_argument("--session", action="append", default=[], metavar="IMAGES_DIR:REFERENCE:POINTS.json",
                   help="another capture session (repeatable); each becomes its own scene")
    p.add_argument("--sessions", type=Path, help='JSON list of sessions: [{"images", "reference", "points", "camera"?}]')
    p.add_argument("--out", required=True, type=Path, help="BOP dataset folder to write")
    p.add_argument("--model", type=Path, help="CAD model (.stl/.obj/.ply, model frame: z = axis; default: the 23G trocar)")
    p.add_argument("--model-scale", type=POSITIVE, default=1.0, help="multiply the CAD's vertices (1000 for metres)")
    p.add_argument("--keypoints", type=Path, help='model keypoints JSON {"name": [x, y, z], ...} [mm] (with --model)')
    p.add_argument("--gui", action="store_true", help="click the keypoints and nudge the pose in a window (needs opencv-python)")
    p.add_argument("--max-reproj-px", type=float, default=1.0,
                   help="leave out images whose board RMS reprojection error exceeds this (default 1.0 px)")
    p.add_argument("--max-click-rms-px", type=float, default=None,
                   help="refuse a session whose clicked reference points fit with more than this PnP RMS "
                   "(default 6 px; the error names the worst point)")
    p.add_argument("--min-markers", type=int, default=4, help="fewest board markers for a usable pose (default 4)")
    p.add_argument("--split", default="train", help="BOP split name (default train)")
    p.add_argument("--obj-id", type=bounded(int, 1), default=1, metavar="N",
                   help="the model's BOP obj_id in scene_gt.json and models/ (default 1; another object beside "
                        "an earlier split's needs its own)")
    p.add_argument("--image-format", choices=("png", "jpg"), default="png", help="format of the written images")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier annotation in --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_annotate, out_is_folder=True)


def _copy_camera(args) -> int:
    """``calibrate --from-camera CAM --out FILE``: CAM (a bag's CameraInfo topic, or a camera file
    of another format) written as calibrate writes its own, for the tools that read one file."""
    import numpy as np

    from ..camera import load_camera, save_camera
    from ..camera.io import check_camera_out

    # the board options would silently do nothing: no board is looked at
    unused = [name for name, given in (
        ("board images", args.images), ("--board", args.board is not None), ("--report", args.report),
        ("--plot", args.plot is not None and str(args.plot) != "none"), ("--fix-aspect", args.fix_aspect),
        ("--zero-distortion", args.zero_distortion), ("--fix-k3", args.fix_k3),
        ("--fix-principal-point", args.fix_principal_point)) if given]
    if unused:
        raise TrocarposeError(f"calibrate --from-camera: writes that camera as it is; {', '.join(unused)} "
                              f"{'is' if len(unused) == 1 else 'are'} for calibrating from a board")
    check_camera_out(args.out)
    camera = load_camera(args.from_camera)
    save_camera(camera, args.out)
    print(f"{args.from_camera}: {camera.width}x{camera.height} px, fx {camera.fx:.2f}, fy {camera.fy:.2f}, "
          f"cx {camera.cx:.2f}, cy {camera.cy:.2f} px, distortion {np.round(camera.dist, 6).tolist()}")
    print(f"wrote {args.out}")
    return 0


def _calibrate(args) -> int:
    import json

    from tqdm import tqdm

    from ..camera import save_camera
    from ..camera.io import check_camera_out
    from ..io.images import shown_name
    from .board import parse_board
    from .board_pose import SPEC_SUSPECT_PX
    from .calibrate import LOOSE_DIST_MIN, calibrate_camera, format_report, read_image

    if args.from_camera is not None:
        return _copy_camera(args)
    if not args.images or args.board is None:
        raise TrocarposeError("calibrate: give the board images and --board SPEC (or --from-camera CAM to write "
                              "an existing calibration)")
    board = parse_board(args.board)
    check_camera_out(args.out)
    if args.plot is not None and str(args.plot) != "none":
        from ..evaluate.plots import check_plot_path

        check_plot_path(args.plot)
    from ..io.frames import expand_image_paths

    images = expand_image_paths(args.images, must_exist=True)
    plot = args.plot if args.plot is not None else args.out.with_name(args.out.stem + "_calibration.png")
    # the plot beside a camera file written into the image folder: an earlier run's plot is not a
    # view of the board (and is replaced by this run's)
    images = [p for p in images if str(plot) == "none" or p.resolve() != plot.resolve()]
    if not images:
        raise TrocarposeError(f"calibrate: no images besides the calibration plot {plot}")
    from collections import Counter

    seen, skipped = {}, {}  # name -> (image size, board observation)
    for p in tqdm(images, desc="detect board", unit="img", file=sys.stderr, disable=args.no_progress):
        name = shown_name(p)  # the report, plot and JSON name it: valid text even for a Latin-1 name
        try:
            img = read_image(p)
        except TrocarposeError as exc:
            skipped[name] = str(exc).removeprefix(f"{p}: ")  # the report names the image already
            continue
        obs = board.detect(img)
        if obs is None and board.last_miss:  # more is known than "not found": a likely wrong SPEC
            skipped[name] = f"board not found: {board.last_miss}"
            continue
        seen[name] = ((img.shape[1], img.shape[0]), obs)
    if not seen and not skipped:
        raise TrocarposeError("calibrate: none of the images could be read")
    # The size most board views have is the camera's; a stray image of another size (one that
    # sorts first, say) is left out, rather than all the others.  Images without the board do
    # not vote: they would outvote the views of a camera that saw it.
    votes = Counter(hw for hw, obs in seen.values() if obs is not None).most_common()
    if len(votes) > 1 and votes[0][1] == votes[1][1]:
        raise TrocarposeError(f"calibrate: the board views have two image sizes, {votes[0][1]} each "
                              f"({votes[0][0][0]}x{votes[0][0][1]} and {votes[1][0][0]}x{votes[1][0][1]}): "
                              "calibrate one camera (one image size) at a time")
    # no board view at all: calibrate_camera says so, with each image's reason
    size = votes[0][0] if votes else next(iter(seen.values()))[0] if seen else (0, 0)
    observations = {}
    for name, (hw, obs) in seen.items():
        if hw != size and votes:
            skipped[name] = f"image is {hw[0]}x{hw[1]}, the board views are {size[0]}x{size[1]}"
        else:
            observations[name] = obs
    kw = dict(fix_aspect=args.fix_aspect, zero_distortion=args.zero_distortion,
              fix_principal_point=args.fix_principal_point, skipped=skipped)

    def fit(fix_k3: bool):
        result = calibrate_camera(observations, size, fix_k3=fix_k3, **kw)
        # Points that no camera fits (tens of pixels) are markers placed where the SPEC says
        # they are not: a wrong COLSxROWS, gap or first id.  Such a file must not be written:
        # its intrinsics are nonsense that a script would go on with.
        problem = result.camera.intrinsics_problem()
        if (result.rms_px > SPEC_SUSPECT_PX or problem) and args.zero_distortion:
            # a wide lens fitted as a pinhole misses by tens of pixels too: the flag, not the SPEC
            raise TrocarposeError(
                f"calibrate: with --zero-distortion the board points fit no camera (RMS reprojection error "
                f"{result.rms_px:.1f} px" + (f"; {problem}" if problem else "") + "): the lens distorts; drop "
                f"--zero-distortion (else check the board SPEC '{board.text}'); no camera file written")
        if result.rms_px > SPEC_SUSPECT_PX or problem:
            raise TrocarposeError(
                f"calibrate: the board points fit no camera (RMS reprojection error {result.rms_px:.1f} px"
                + (f"; {problem}" if problem else "") + f"): check the board SPEC '{board.text}' (COLSxROWS, "
                "dictionary, first id, sizes in mm) against the printed board; no camera file written")
        return result

    result = fit(args.fix_k3)
    problem = result.camera.distortion_problem()
    free_k3 = not (args.fix_k3 or args.zero_distortion)
    k3 = float(result.camera.dist[4]) if len(result.camera.dist) > 4 else 0.0
    k3_std = result.std.get("k3", 0.0)
    if free_k3 and (problem or (abs(k3) > LOOSE_DIST_MIN and k3_std > 0.5 * abs(k3))):
        # k3 is the first coefficient to run away when the views do not reach the image corners;
        # one the views do not pin down (1 sigma above half its size) bends the corner rays by
        # degrees while the RMS stays low, and k3 = 0 is the better guess for it
        why = (f"the fitted distortion is not a lens of this camera ({problem}; k3 = {k3:.3g})" if problem
               else f"k3 = {k3:+.3g} ± {k3_std:.2g} is not pinned down by the views")
        print(f"warning: {why}; fitted again with k3 = 0, as --fix-k3 does", file=sys.stderr)
        result = fit(True)
        problem = result.camera.distortion_problem()
    if problem:
        raise TrocarposeError(f"calibrate: the fitted distortion is not a lens of this camera ({problem}); "
                              "take more views that reach the image corners, or pass --zero-distortion")
    save_camera(result.camera, args.out)
    print(format_report(result))
    print(f"wrote {args.out}")
    if str(plot) != "none":
        from .calibrate import plot_calibration

        plot_calibration(result, observations, plot)
        print(f"wrote {plot}")
    if args.report:
        from ..datasets.jsonio import save_json

        d = result.to_dict()
        d["board"] = board.text
        save_json(args.report, json.loads(json.dumps(d)))
        print(f"wrote {args.report}")
    return 0


def _board_pose(args) -> int:
    import numpy as np
    from tqdm import tqdm

    from ..camera import load_camera
    from ..datasets.jsonio import save_json
    from .board import parse_board
    from .board_pose import BoardPose, estimate_board_pose
    from ..io.images import shown_name
    from .calibrate import read_image

    if args.min_markers < 1:
        raise TrocarposeError(f"--min-markers: must be >= 1, got {args.min_markers}")
    if not (np.isfinite(args.max_reproj_px) and args.max_reproj_px > 0):
        raise TrocarposeError(f"--max-reproj-px: must be a positive number of pixels, got {args.max_reproj_px}")
    board = parse_board(args.board)
    camera = load_camera(args.camera)
    if not board.orientation_unique:
        print(f"warning: board '{board.text}': a checkerboard's frame may flip by 180° between views", file=sys.stderr)
    poses = []
    from ..io.frames import expand_image_paths

    images = expand_image_paths(args.images, must_exist=True)
    # entries are named by file name, or by the path as given when two folders share names
    names = [shown_name(p.name) for p in images]
    if len(set(names)) < len(names):
        names = [shown_name(p) for p in images]
    for p, name in zip(tqdm(images, desc="board pose", unit="img", file=sys.stderr, disable=args.no_progress), names):
        try:
            img = read_image(p)
            camera.check_image(img, str(p))
        except TrocarposeError as exc:
            poses.append(BoardPose(name, False, 0, reason=str(exc).removeprefix(f"{p}: ")))
            continue
        poses.append(estimate_board_pose(img, camera, board, name, min_markers=args.min_markers,
                                         max_reproj_px=args.max_reproj_px))
    entries = [bp.to_json() for bp in poses]
    save_json(args.out, entries)
    ok = [bp for bp in poses if bp.ok]
    msg = f"usable board pose in {len(ok)} of {len(poses)} images"
    if ok:
        e = np.array([bp.reproj_rms_px for bp in ok])
        msg += f"; reprojection RMS median {np.median(e):.3f} px, max {e.max():.3f} px"
    print(msg)
    for bp in poses:
        if not bp.ok:
            print(f"  {bp.image}: {bp.reason}")
        elif bp.reason:
            print(f"  {bp.image}: note: {bp.reason}")
    print(f"wrote {args.out}")
    # Views without the board are normal in a capture, but none at all means a wrong camera
    # file or board spec: an error, so that a script does not go on with an empty result.
    if not ok:
        raise TrocarposeError(f"no usable board pose in any of the {len(poses)} images (first: {poses[0].image}: "
                              f"{poses[0].reason})")
    return 0


def _load_keypoints(path: Path) -> dict:
    import numpy as np

    from ..datasets.jsonio import load_json

    data = load_json(path, "keypoints file")
    if not isinstance(data, dict) or not data:
        raise TrocarposeError(f'{path}: expected {{"name": [x, y, z], ...}} in mm')
    out = {}
    for k, v in data.items():
        try:
            a = np.asarray(v, dtype=float).ravel()
        except (TypeError, ValueError):
            a = np.zeros(0)
        if a.size != 3 or not np.all(np.isfinite(a)):
            raise TrocarposeError(f"{path}: keypoint '{k}' must be [x, y, z] in mm")
        out[str(k)] = a
    return out


def _annotate(args) -> int:
    from ..camera import load_camera
    from .algorithm1 import Session, annotate, load_sessions_json
    from .board import parse_board

    if args.gui:
        from .gui import require_gui

        require_gui()
    sessions = []
    if args.images_dir is not None:
        if args.gui and args.reference and not args.correspondences:
            # the clicks have to be kept somewhere: beside the dataset they make, and said where
            args.correspondences = Path(args.out) / "points.json"
            print(f"annotate --gui: the clicked points are saved to {args.correspondences} "
                  "(--correspondences to choose)", file=sys.stderr)
        if not args.reference or not args.correspondences:
            raise TrocarposeError("annotate IMAGES_DIR needs --reference IMAGE and --correspondences POINTS.json "
                                  "(with --gui: where the clicks are saved; default OUT/points.json)")
        sessions.append(Session(args.images_dir, args.reference, args.correspondences))
    elif args.reference or args.correspondences:
        raise TrocarposeError("--reference/--correspondences belong to IMAGES_DIR (or use --session DIR:REF:POINTS)")
    sessions += [Session.parse(s) for s in args.session]
    if args.sessions:
        sessions += load_sessions_json(args.sessions)
    if not sessions:
        raise TrocarposeError("annotate: give IMAGES_DIR --reference IMAGE --correspondences POINTS.json, or --session")
    if args.min_markers < 1:
        raise TrocarposeError(f"--min-markers: must be >= 1, got {args.min_markers}")
    board = parse_board(args.board)
    camera = load_camera(args.camera)
    mesh, keypoints = None, None
    if args.model is not None:
        from ..trocar import frame_note, load_cad

        mesh = load_cad(args.model, args.model_scale)
        note = frame_note(mesh, str(args.model))
        if note:
            print(f"annotate: {note}", file=sys.stderr)
        keypoints = _load_keypoints(args.keypoints) if args.keypoints else {}
    elif args.keypoints:
        from ..trocar import TROCAR_23G, make_trocar_mesh

        mesh = make_trocar_mesh(TROCAR_23G)
        keypoints = _load_keypoints(args.keypoints)
    from ..datasets.bop import check_split_name

    check_split_name(args.split)
    report = annotate(
        sessions, camera, board, args.out, mesh=mesh, keypoints=keypoints, max_reproj_px=args.max_reproj_px,
        min_markers=args.min_markers, max_click_rms_px=args.max_click_rms_px, split=args.split, rgb_ext="." + args.image_format, gui=args.gui,
        overwrite=args.overwrite, progress=not args.no_progress, camera_loader=load_camera, obj_id=args.obj_id,
        input_paths=tuple(p for p in (args.camera, args.model, args.keypoints, args.sessions) if p),
    )
    print(report.summary())
    if report.interrupted:
        print(f"trocarpose annotate: {stop_word()}; {args.out} holds the images annotated before it "
              "(run again with --overwrite to redo them all)", file=sys.stderr)
        return 130
    return 0 if any(s.annotated for s in report.sessions) else 1
