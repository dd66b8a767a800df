"""Overlay of tracked trocars on the frame (the Colibri5 paper's Fig. 6).

Each trocar's model is rendered at its estimated pose (in a per-id colour, so it stands out
from the real bronze hub), alpha-blended onto the frame; its axis (an arrow of ``axis_mm`` from
the entry point), box, id, status and score are drawn, and a zoomed inset per trocar (frames >= 640 px wide) is put along
the right edge (the left one when fewer trocars lie under it) so that 20 px trocars can be judged by eye.  Falls back to drawing the model's rim
circles when no EGL context is available.
"""

from __future__ import annotations

import numpy as np

from ..camera import Camera

# BGR colours per id (cycled), chosen to differ from bronze and sclera
ID_COLORS = [(60, 220, 60), (255, 200, 0), (255, 80, 255), (0, 140, 255), (255, 255, 80), (80, 80, 255)]
STATUS_MARK = {"new": "+", "tracked": "", "predicted": "?"}


def id_color(track_id: int) -> tuple[int, int, int]:
    return ID_COLORS[(int(track_id) - 1) % len(ID_COLORS)]


def hershey_text(text: str) -> str:
    """``text`` as OpenCV's Hershey fonts can draw it: ASCII, anything else as "?".  A file name
    that is not valid UTF-8 (a lone surrogate in Python) crashes ``cv2.putText`` outright."""
    return str(text).encode("ascii", errors="replace").decode("ascii")


def outlined_text(img: np.ndarray, text: str, org: tuple[int, int], scale: float, color, outline=(0, 0, 0)) -> None:
    """Text with a 1-px outline, legible on any background.  The outline is the thin text stamped at
    the 8 neighbouring offsets: a thicker stroke would not do, because OpenCV's Hershey glyph advance
    grows with the thickness and the two strings drift apart along the line."""
    import cv2

    text = hershey_text(text)
    x, y = int(org[0]), int(org[1])
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            if dx or dy:
                cv2.putText(img, text, (x + dx, y + dy), cv2.FONT_HERSHEY_SIMPLEX, scale, outline, 1, cv2.LINE_AA)
    cv2.putText(img, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, color, 1, cv2.LINE_AA)


class Overlay:
    """Draws tracks on frames of one camera; ``draw(image, tracks, record=None) -> image``."""

    def __init__(self, camera: Camera, axis_mm: float = 6.0, blend: float = 0.6, insets: bool = True,
                 inset_px: int = 40, inset_zoom: int = 4, use_renderer: bool = True):
        import cv2

        self.cv2 = cv2
        self.camera = camera
        self.axis_mm, self.blend, self.insets = float(axis_mm), float(blend), insets
        self.inset_px, self.inset_zoom = int(inset_px), int(inset_zoom)
        self.renderer = None
        self.render_error = None
        self._lens = None  # (K, pad, map) of the camera's lens canvas, made on first use
        self._res = None  # the last render, whose buffers the next one reuses
        if use_renderer:
            try:
                from ..render import Renderer
                from ..trocar import make_trocar_mesh

                self.renderer = Renderer(camera.width, camera.height)
                self.renderer.add_mesh("trocar", make_trocar_mesh())
            except Exception as exc:  # no EGL: draw outlines instead, and say why once
                self.renderer, self.render_error = None, str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        from ..trocar import TROCAR_23G

        self._radius = float(TROCAR_23G.outer_radius)
        self._height = float(TROCAR_23G.height)

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.release()
            self.renderer = None

    # -- drawing ---------------------------------------------------------------------------
    def draw(self, image: np.ndarray | None, tracks: list, record: dict | None = None) -> np.ndarray:
        cv2 = self.cv2
        W, H = self.camera.width, self.camera.height
        if image is None:
            out = np.zeros((H, W, 3), np.uint8)
        elif image.shape[:2] != (H, W):
            out = cv2.resize(image, (W, H), interpolation=cv2.INTER_AREA)
        else:
            out = image.copy()
        drawable = [t for t in tracks if np.all(np.isfinite(t.position_mm)) and t.position_mm[2] > 1.0]
        if drawable:
            if self.renderer is not None:
                self._blend_models(out, drawable)
            else:
                self._draw_rims(out, drawable)
        if self.insets and drawable and W >= 640:  # zoomed from the blended frame, before any label
            self._draw_insets(out, drawable)
        for t in drawable:  # after the insets, so a trocar under the inset column keeps its box and label
            self._annotate(out, t)
        self._header(out, tracks, record)
        return out

    def _blend_models(self, out: np.ndarray, tracks: list) -> None:
        from ..geometry import R_from_axis
        from ..render import Material, RenderObject

        objs = []
        for i, t in enumerate(tracks):
            b, g, r = id_color(t.track_id)
            mat = Material(color=(r / 255.0, g / 255.0, b / 255.0), metallic=0.3, roughness=0.5)
            objs.append(RenderObject("trocar", R_from_axis(t.axis), t.position_mm, mat, inst_id=i + 1))
        if self.camera.has_distortion:  # a pinhole render of all the lens sees, passed through the lens
            if self._lens is None:
                self._lens = self.camera.lens_canvas()
            K, (left, top, right, bottom), lens_map = self._lens
            res = self.renderer.render(K, objs, self.camera.width + left + right, self.camera.height + top + bottom)
            self._blend_through_lens(out, res.rgb, res.alpha, lens_map)
            return
        # the previous frame's buffers (only the boxes it drew are cleared): no full-frame allocations
        res = self._res = self.renderer.render(self.camera.K, objs, out=self._res)
        drawn = res.alpha > 0
        rows, cols = np.flatnonzero(drawn.any(axis=1)), np.flatnonzero(drawn.any(axis=0))
        if len(rows) == 0:
            return
        # blend only where drawn (the box of the drawn pixels; alpha and the products there only)
        sl = (slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1))
        a = (self.blend * res.alpha[sl])[..., None]
        rend = res.rgb[sl][..., ::-1].astype(np.float32)
        out[sl] = (out[sl].astype(np.float32) * (1.0 - a) + rend * a).astype(np.uint8)

    def _blend_through_lens(self, out: np.ndarray, rgb: np.ndarray, alpha: np.ndarray, lens_map: np.ndarray) -> None:
        """Blend a pinhole canvas render (rgb, alpha) into the captured image ``out``: each
        captured pixel near the models samples the canvas where ``lens_map`` (H,W,2) says
        (as ``trocarpose synth --distort`` makes images)."""
        cv2 = self.cv2
        a_map = cv2.remap(alpha.astype(np.float32), lens_map[..., 0], lens_map[..., 1], cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT)
        ys, xs = np.nonzero(a_map > 0)
        if len(ys) == 0:
            return
        y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1  # blend only where drawn
        m = lens_map[y0:y1, x0:x1]
        rend = cv2.remap(rgb, m[..., 0], m[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        a = (self.blend * a_map[y0:y1, x0:x1])[..., None]
        sl = (slice(y0, y1), slice(x0, x1))
        out[sl] = (out[sl].astype(np.float32) * (1.0 - a) + rend[..., ::-1].astype(np.float32) * a).astype(np.uint8)

    def _draw_rims(self, out: np.ndarray, tracks: list) -> None:
        from ..geometry import R_from_axis

        ang = np.linspace(0, 2 * np.pi, 33)
        circle = np.column_stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)]) * self._radius
        for t in tracks:
            R = R_from_axis(t.axis)
            for z in (0.0, self._height):
                P = (circle + [0, 0, z]) @ R.T + t.position_mm
                if np.all(P[:, 2] > 1.0):
                    uv = self.camera.project(P)
                    self.cv2.polylines(out, [np.round(uv).astype(np.int32)], True, id_color(t.track_id), 1, self.cv2.LINE_AA)

    def _annotate(self, out: np.ndarray, t) -> None:
        cv2 = self.cv2
        col = id_color(t.track_id)
        p0 = t.position_mm
        p1 = p0 + self.axis_mm * t.axis
        if p1[2] > 1.0:
            uv = self.camera.project(np.array([p0, p1]))
            a, b = (tuple(int(round(v)) for v in q) for q in uv)
            cv2.arrowedLine(out, a, b, (0, 0, 255), 2, cv2.LINE_AA, tipLength=0.25)
        x, y, w, h = (int(round(v)) for v in np.nan_to_num(t.bbox))
        cv2.rectangle(out, (x - 2, y - 2), (x + w + 2, y + h + 2), col, 1, cv2.LINE_AA)
        label = f"#{t.track_id}{STATUS_MARK.get(t.status, '')} {t.score:.2f}"
        if t.status == "predicted":
            label += " pred"
        outlined_text(out, label, (x, max(y - 6, 12)), 0.5, col)

    def _draw_insets(self, out: np.ndarray, tracks: list) -> None:
        """Zoomed views of the blended model (without labels) along the right edge, or the left one
        when fewer trocars lie under it."""
        cv2 = self.cv2
        H, W = out.shape[:2]
        s, z = self.inset_px, self.inset_zoom
        side = s * z
        shown = sorted(tracks, key=lambda t: t.track_id)[: max(1, (H - 40) // (side + 8))]
        bottom = 8 + (side + 8) * len(shown)

        def covered(x_lo: float) -> int:
            return sum(1 for t in tracks if np.all(np.isfinite(t.bbox)) and t.bbox[0] < x_lo + side + 8
                       and t.bbox[0] + t.bbox[2] > x_lo - 8 and t.bbox[1] < bottom)

        x_at = W - 8 - side
        if covered(8) < covered(x_at):
            x_at = 8
        crops = []  # all cut before any inset is drawn over ``out`` (no full-frame copy)
        for t in shown:
            c = t.bbox[:2] + t.bbox[2:] / 2.0
            x0 = int(np.clip(round(c[0] - s / 2), 0, W - s))
            y0 = int(np.clip(round(c[1] - s / 2), 0, H - s))
            crops.append(out[y0:y0 + s, x0:x0 + s].copy())
        for k, (t, crop) in enumerate(zip(shown, crops)):
            big = cv2.resize(crop, (side, side), interpolation=cv2.INTER_NEAREST)
            y_at = 8 + (side + 8) * k
            if x_at < 0 or y_at + side > H:
                break
            out[y_at:y_at + side, x_at:x_at + side] = big
            col = id_color(t.track_id)
            cv2.rectangle(out, (x_at - 1, y_at - 1), (x_at + side, y_at + side), col, 2)
            txt = f"#{t.track_id} z={t.position_mm[2]:.1f}mm"
            outlined_text(out, txt, (x_at + 4, y_at + side - 6), 0.45, col)

    def _header(self, out: np.ndarray, tracks: list, record: dict | None) -> None:
        cv2 = self.cv2
        if record is None:
            return
        if "error" in record:
            txt = f"frame {record['frame']}: {record['error']}"[:120]
            col = (0, 0, 255)
        else:
            ms = record.get("ms", {})
            txt = (f"frame {record['frame']}  trocars {len(tracks)}  "
                   f"{ms.get('total', 0):.1f} ms (det {ms.get('detect', 0):.1f}, pose {ms.get('pose', 0):.1f})")
            col = (255, 255, 255)
        outlined_text(out, txt, (10, 24), 0.6, col)


class OverlayWriter:
    """Overlay + a video file or image folder writer (``trocarpose.io.open_writer``)."""

    def __init__(self, camera: Camera, path, fps: float = 30.0, **overlay_kw):
        from ..io import open_writer

        self.writer = open_writer(path, fps, size=(camera.width, camera.height))  # the overlay's frames are the camera's size
        self.overlay = Overlay(camera, **overlay_kw)
        self.path = path

    @property
    def frames(self) -> int:
        """Frames written (a stop between a frame's line and its picture checks it)."""
        return self.writer.count

    def write(self, image, tracks, record=None) -> np.ndarray:
        vis = self.overlay.draw(image, tracks, record)
        self.writer.write(vis)
        return vis

    def close(self) -> None:
        self.writer.close()
        self.overlay.close()
