"""Interactive reference annotation (``trocarpose annotate --gui``): click keypoints, nudge, approve.

Needs OpenCV's window support (highgui), which the ``opencv-python-headless`` wheel this package
depends on leaves out; :func:`require_gui` explains how to get it.

Workflow in the window:
1. the full reference image: click the trocar to zoom in on it;
2. the zoomed crop: click each named keypoint in turn (the name is shown at the top);
   ``n`` skips a point you cannot see, ``u`` / Backspace undoes, ``+`` / ``-`` change the zoom,
   Enter finishes (4 points at least, 6 or more recommended);
3. the model's contour over the crop at the PnP pose: nudge it with
   ``a``/``d`` (x), ``w``/``s`` (y), ``r``/``f`` (depth), ``i``/``k`` and ``j``/``l`` (tilt),
   ``[`` / ``]`` halve / double the step; ``c`` goes back to clicking; Enter approves; Esc aborts.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..errors import TrocarposeError
from ..geometry import Rt_to_T, rvec_to_R

WINDOW = "trocarpose annotate"


def _headless_version() -> str:
    """The installed opencv-python-headless release (e.g. 5.1.0.95): pip knows no 'opencv-python==5.1.0',
    the version cv2.__version__ gives."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("opencv-python-headless")
    except PackageNotFoundError:
        return cv2.__version__


def require_gui() -> None:
    """Raise a clear TrocarposeError when OpenCV was built without window support."""
    try:
        cv2.namedWindow("trocarpose-gui-check", cv2.WINDOW_NORMAL)
        cv2.destroyWindow("trocarpose-gui-check")
    except cv2.error:
        raise TrocarposeError(
            "--gui needs OpenCV's window support, which opencv-python-headless does not include: "
            f"pip uninstall -y opencv-python-headless && pip install 'opencv-python=={_headless_version()}' "
            "(or click the points elsewhere and pass them with --correspondences POINTS.json)"
        ) from None


class _Clicks:
    def __init__(self):
        self.pos = None

    def __call__(self, event, x, y, flags, param):
        if event == cv2.EVENT_LBUTTONDOWN:
            self.pos = (x, y)


def _crop(image, centre, half, zoom):
    """A zoomed crop and the mapping crop px -> image px."""
    x0, y0 = centre[0] - half, centre[1] - half
    size = int(round(2 * half * zoom))
    M = np.array([[zoom, 0, (-x0 + 0.5) * zoom - 0.5], [0, zoom, (-y0 + 0.5) * zoom - 0.5]])
    crop = cv2.warpAffine(image, M, (size, size), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_CONSTANT)

    def to_image(u, v):
        return (u + 0.5) / zoom - 0.5 + x0, (v + 0.5) / zoom - 0.5 + y0

    def to_crop(u, v):
        return (u - x0 + 0.5) * zoom - 0.5, (v - y0 + 0.5) * zoom - 0.5

    return crop, to_image, to_crop


def _label(img, text, y=22):
    from ..track.overlay import outlined_text

    outlined_text(img, text, (8, y), 0.55, (255, 255, 255))


def _wait(clicks: _Clicks) -> tuple[int, tuple[int, int] | None]:
    while True:
        key = cv2.waitKey(30)
        if clicks.pos is not None:
            pos, clicks.pos = clicks.pos, None
            return -1, pos
        if key != -1:
            return key & 0xFF, None
        if cv2.getWindowProperty(WINDOW, cv2.WND_PROP_VISIBLE) < 1:
            raise TrocarposeError("annotation window closed: nothing was saved")


def annotate_reference(image, camera, mesh, keypoints: dict, initial: dict, axis_len_mm: float,
                       title: str = "") -> tuple[list[str], np.ndarray, np.ndarray]:
    """Run the window; returns (names, uv (N,2) in the undistorted image, approved T_cam<-model)."""
    require_gui()
    from ..render import RenderObject, Renderer
    from .pnp import pnp_from_points
    from .qa import draw_overlay

    clicks = _Clicks()
    cv2.namedWindow(WINDOW, cv2.WINDOW_AUTOSIZE)
    cv2.setMouseCallback(WINDOW, clicks)
    H, W = image.shape[:2]
    names_all = list(keypoints)
    points = dict(initial)
    try:
        # 1. where is the trocar?
        if points:
            centre = np.mean(np.array(list(points.values()), float), axis=0)
        else:
            view = image.copy()
            scale = min(1.0, 1200.0 / W)
            view = cv2.resize(view, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
            _label(view, f"{title}: click the trocar (Esc: abort)")
            cv2.imshow(WINDOW, view)
            while True:
                key, pos = _wait(clicks)
                if key == 27:
                    raise TrocarposeError("annotation aborted")
                if pos is not None:
                    centre = np.array(pos, float) / scale
                    break
        half, zoom = 40.0, 10.0
        renderer = Renderer(W, H)
        renderer.add_mesh("obj", mesh)
        try:
            while True:
                # 2. click the keypoints
                idx = 0
                order = list(names_all)
                while True:
                    crop, to_image, to_crop = _crop(image, centre, half, zoom)
                    for n, (u, v) in points.items():
                        cu, cv_ = to_crop(u, v)
                        cv2.drawMarker(crop, (int(round(cu)), int(round(cv_))), (0, 220, 255), cv2.MARKER_CROSS, 14, 1)
                        cv2.putText(crop, n, (int(cu) + 6, int(cv_) - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 220, 255), 1)
                    current = order[idx] if idx < len(order) else None
                    _label(crop, f"click: {current}" if current else "all points done: Enter")
                    _label(crop, "n skip  u undo  +/- zoom  Enter done  Esc abort", crop.shape[0] - 10)
                    cv2.imshow(WINDOW, crop)
                    key, pos = _wait(clicks)
                    if pos is not None and current is not None:
                        points[current] = np.array(to_image(*pos))
                        idx += 1
                    elif key == 27:
                        raise TrocarposeError("annotation aborted")
                    elif key == ord("n"):
                        idx = min(idx + 1, len(order))
                    elif key in (ord("u"), 8) and idx > 0:
                        idx -= 1
                        points.pop(order[idx], None)
                    elif key in (ord("+"), ord("=")):
                        zoom *= 1.25
                    elif key == ord("-"):
                        zoom /= 1.25
                    elif key in (13, 10):
                        if len(points) >= 4:
                            break
                names = [n for n in names_all if n in points]
                uv = np.array([points[n] for n in names], float)
                xyz = np.array([keypoints[n] for n in names], float)
                pose = pnp_from_points(xyz, uv, camera.K)
                T = Rt_to_T(pose.R, pose.t)
                # 3. nudge and approve
                step_mm, step_deg = 0.02, 0.25
                back = False
                while True:
                    inst, full = renderer.render_masks(camera.K, [RenderObject("obj", T[:3, :3], T[:3, 3])], W, H)
                    proj = cv2.projectPoints(xyz, cv2.Rodrigues(T[:3, :3])[0], T[:3, 3], camera.K, None)[0].reshape(-1, 2)
                    rms = float(np.sqrt(np.mean(np.sum((proj - uv) ** 2, axis=1))))
                    over = draw_overlay(image, camera.K, full[0], T, None, axis_len_mm, clicked_uv=uv, reprojected_uv=proj)
                    crop, _, _ = _crop(over, centre, half, zoom)
                    _label(crop, f"RMS {rms:.2f} px  step {step_mm:.3f} mm / {step_deg:.2f} deg")
                    _label(crop, "wasd/rf move  ijkl tilt  [ ] step  c re-click  Enter approve  Esc abort",
                           crop.shape[0] - 10)
                    cv2.imshow(WINDOW, crop)
                    key, _ = _wait(clicks)
                    moves = {ord("a"): (-step_mm, 0, 0), ord("d"): (step_mm, 0, 0), ord("w"): (0, -step_mm, 0),
                             ord("s"): (0, step_mm, 0), ord("r"): (0, 0, -step_mm), ord("f"): (0, 0, step_mm)}
                    turns = {ord("i"): (-step_deg, 0, 0), ord("k"): (step_deg, 0, 0),
                             ord("j"): (0, -step_deg, 0), ord("l"): (0, step_deg, 0)}
                    if key in moves:
                        T = T.copy()
                        T[:3, 3] += moves[key]
                    elif key in turns:
                        # Tilt about the model origin, axes of the camera frame.
                        Rn = rvec_to_R(np.radians(np.array(turns[key], float)))
                        T = T.copy()
                        T[:3, :3] = Rn @ T[:3, :3]
                    elif key == ord("["):
                        step_mm, step_deg = step_mm / 2, step_deg / 2
                    elif key == ord("]"):
                        step_mm, step_deg = step_mm * 2, step_deg * 2
                    elif key == ord("c"):
                        back = True
                        break
                    elif key in (13, 10):
                        return names, uv, T
                    elif key == 27:
                        raise TrocarposeError("annotation aborted")
                if back:
                    continue
        finally:
            renderer.release()
    finally:
        cv2.destroyWindow(WINDOW)
