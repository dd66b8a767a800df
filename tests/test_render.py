"""Headless renderer: exactness against an independent ray caster (embree), compositing, errors."""

import cv2
import numpy as np
import pytest
import trimesh
from scipy import ndimage

from trocarpose.camera import Camera
from trocarpose.errors import TrocarposeError
from trocarpose.geometry import R_from_axis
from trocarpose.render import (
    EGL_PACKAGES,
    Light,
    Material,
    Renderer,
    RenderObject,
    egl_error_message,
    gl_projection_from_K,
    project_vertices_bbox,
)
from trocarpose.trocar import instrument_pose_through_trocar, make_instrument_mesh, make_trocar_mesh, sclera_clip_plane

W, H = 1280, 960
K = np.array([[1075.0, 0.0, 641.3], [0.0, 1068.0, 477.8], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def meshes():
    return {"trocar": make_trocar_mesh(), "tool": make_instrument_mesh()}


@pytest.fixture(scope="module")
def renderer(meshes):
    r = Renderer(W, H)
    for k, m in meshes.items():
        r.add_mesh(k, m)
    yield r
    r.release()


def ray_cast(scene, K, width, height, box=None):
    """Independent oracle: one embree ray per pixel centre through OpenCV's unprojection K^-1 [u, v, 1].

    scene: [(inst_id, mesh, R, t)]; box: (x0, y0, x1, y1) pixel range to cast (others miss).
    Returns inst (H,W) int32 of the nearest hit and its camera z (H,W) float32.
    """
    x0, y0, x1, y1 = box or (0, 0, width, height)
    us, vs = np.meshgrid(np.arange(x0, x1), np.arange(y0, y1))
    dirs = np.stack([us.ravel(), vs.ravel(), np.ones(us.size)], 1) @ np.linalg.inv(K).T
    best = np.full(len(dirs), np.inf)
    ids = np.zeros(len(dirs), np.int32)
    for iid, mesh, R, t in scene:
        m = mesh.copy()
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t
        m.apply_transform(T)
        caster = trimesh.ray.ray_pyembree.RayMeshIntersector(m)
        loc, ray, _ = caster.intersects_location(np.zeros_like(dirs), dirs, multiple_hits=False)
        closer = loc[:, 2] < best[ray]
        best[ray[closer]] = loc[closer, 2]
        ids[ray[closer]] = iid
    inst = np.zeros((height, width), np.int32)
    z = np.zeros((height, width), np.float32)
    hit = np.isfinite(best)
    inst[vs.ravel()[hit], us.ravel()[hit]] = ids[hit]
    z[vs.ravel()[hit], us.ravel()[hit]] = best[hit]
    return inst, z


def cast_box(mesh, K, R, t, pad=4):
    x, y, w, h = project_vertices_bbox(mesh.vertices, K, R, t)
    return (max(0, x - pad), max(0, y - pad), min(W, x + w + pad), min(H, y + h + pad))


def boundary(mask):
    """Pixels of the mask that touch the outside, and outside pixels that touch the mask."""
    grown = ndimage.binary_dilation(mask, np.ones((3, 3), bool))
    shrunk = ndimage.binary_erosion(mask, np.ones((3, 3), bool))
    return grown & ~shrunk


def test_projection_maps_opencv_pixels_to_gl_pixel_centres():
    P = gl_projection_from_K(K, W, H, 1.0, 2000.0)
    X = np.array([[3.0, -2.0, 150.0], [-40.0, 25.0, 300.0]])
    uv = (X @ K.T)[:, :2] / X[:, 2:]
    clip = np.hstack([X, np.ones((2, 1))]) @ P.T
    ndc = clip[:, :3] / clip[:, 3:]
    window = (ndc[:, :2] + 1.0) / 2.0 * [W, H]
    np.testing.assert_allclose(window, uv + 0.5, atol=1e-9)  # GL pixel centres are at +0.5
    z = np.array([[0, 0, 1.0, 1.0], [0, 0, 2000.0, 1.0]]) @ P.T
    np.testing.assert_allclose(z[:, 2] / z[:, 3], [-1.0, 1.0], atol=1e-12)


def test_large_trocar_matches_ray_caster(renderer, meshes):
    m = meshes["trocar"]
    R = R_from_axis(np.array([0.5, -0.3, -1.0]))
    t = np.array([2.0, -1.5, 32.0])
    res = renderer.render(K, [RenderObject("trocar", R, t, None, 5)])
    ref, ref_z = ray_cast([(5, m, R, t)], K, W, H, cast_box(m, K, R, t))
    a, b = res.inst == 5, ref == 5
    assert b.sum() > 5000  # thousands of pixels
    iou = (a & b).sum() / (a | b).sum()
    assert iou >= 0.99
    centroid_err = np.abs(np.argwhere(a).mean(0) - np.argwhere(b).mean(0))
    assert centroid_err.max() <= 0.1
    assert set(np.unique(res.inst)) == {0, 5}
    both = a & b
    rel = np.abs(res.depth[both] - ref_z[both]) / ref_z[both]
    assert rel.max() < 2e-3
    assert (res.depth[~a] == 0).all()


def test_small_trocars_differ_only_on_the_boundary(renderer, meshes):
    m = meshes["trocar"]
    rng = np.random.default_rng(3)
    for _ in range(4):
        R = R_from_axis(rng.normal(size=3) * [0.6, 0.6, 0.3] + [0, 0, -1])
        t = np.array([rng.uniform(-60, 60), rng.uniform(-40, 40), rng.uniform(130, 170)])
        res = renderer.render(K, [RenderObject("trocar", R, t, None, 1)])
        ref, _ = ray_cast([(1, m, R, t)], K, W, H, cast_box(m, K, R, t))
        a, b = res.inst == 1, ref == 1
        x, y, w, h = project_vertices_bbox(m.vertices, K, R, t)
        assert 12 <= max(w, h) <= 30  # a ~20 px trocar
        diff = a ^ b
        assert (diff & ~boundary(b)).sum() == 0
        assert diff.sum() <= 0.05 * b.sum()


def test_skewed_camera_and_crop_camera(renderer, meshes):
    m = meshes["trocar"]
    Ks = K.copy()
    Ks[0, 1] = 12.0  # skew
    R = R_from_axis(np.array([-0.4, 0.6, -1.0]))
    t = np.array([-4.0, 3.0, 60.0])
    res = renderer.render(Ks, [RenderObject("trocar", R, t, None, 1)])
    ref, _ = ray_cast([(1, m, R, t)], Ks, W, H, cast_box(m, Ks, R, t))
    a, b = res.inst == 1, ref == 1
    assert (a & b).sum() / (a | b).sum() >= 0.99
    # A crop camera (2x zoom around the trocar) is just another K and size.
    x, y, w, h = project_vertices_bbox(m.vertices, K, R, t)
    crop = Camera(K, W, H).cropped(x - 10, y - 10, 2.0, 160)
    res_c = renderer.render(crop.K, [RenderObject("trocar", R, t, None, 1)], width=160, height=160)
    ref_c, _ = ray_cast([(1, m, R, t)], crop.K, 160, 160)
    a, b = res_c.inst == 1, ref_c == 1
    assert b.sum() > 1000
    assert (a & b).sum() / (a | b).sum() >= 0.99
    assert ((a ^ b) & ~boundary(b)).sum() == 0


def test_occlusion_full_and_visible_masks(renderer, meshes):
    """Two overlapping trocars at different depths plus a tool through the near one."""
    rng = np.random.default_rng(11)
    R1 = R_from_axis(np.array([0.6, 0.1, -1.0]))
    t1 = np.array([0.0, 0.0, 70.0])
    R2 = R_from_axis(np.array([-0.2, 0.3, -1.0]))
    t2 = np.array([1.5, 0.8, 80.0])  # behind, partly hidden by trocar 1
    Rt, tt = instrument_pose_through_trocar(R1, t1, rng, insertion_mm=4.0)
    objs = [
        RenderObject("trocar", R1, t1, None, 1),
        RenderObject("trocar", R2, t2, None, 2),
        RenderObject("tool", Rt, tt, Material.steel(), 3),
    ]
    res = renderer.render(K, objs, full_masks=True)
    scene = [(1, meshes["trocar"], R1, t1), (2, meshes["trocar"], R2, t2), (3, meshes["tool"], Rt, tt)]
    boxes = np.array([cast_box(m, K, R, t) for _, m, R, t in scene])
    ref, ref_z = ray_cast(scene, K, W, H, (*boxes[:, :2].min(0), *boxes[:, 2:].max(0)))
    for iid in (1, 2, 3):
        a, b = res.inst == iid, ref == iid
        assert b.sum() > 100
        assert (a & b).sum() / (a | b).sum() >= 0.97
        assert ((a ^ b) & ~boundary(b)).sum() == 0
    hit = (res.inst > 0) & (ref > 0)
    assert np.median(np.abs(res.depth[hit] - ref_z[hit]) / ref_z[hit]) < 1e-4
    # Full masks ignore occlusion: each equals that object's ray cast alone.
    for i, (iid, mesh, R, t) in enumerate(scene):
        alone, _ = ray_cast([(iid, mesh, R, t)], K, W, H, cast_box(mesh, K, R, t))
        full, visib = res.masks_all(i), res.mask_visib(i)
        assert (visib & ~full).sum() == 0  # visible part inside the full silhouette
        b = alone == iid
        assert (full & b).sum() / (full | b).sum() >= 0.97
        assert ((full ^ b) & ~boundary(b)).sum() == 0
    assert res.masks_all(1).sum() > res.mask_visib(1).sum()  # trocar 2 really is occluded
    # The mask-only path (image camera, no shading) agrees up to pixel centres on an edge, and
    # its own visible masks lie inside its full masks exactly.
    inst2, full2 = renderer.render_masks(K, objs)
    for i, (f1, f2) in enumerate(zip(res.full_masks, full2)):
        v1, v2 = res.inst == objs[i].inst_id, inst2 == objs[i].inst_id
        assert (v1 ^ v2).sum() <= 3 and (f1 ^ f2).sum() <= 3
        assert (v2 & ~f2).sum() == 0


def test_silhouette_extent_matches_cv2_projection(renderer, meshes):
    m = meshes["trocar"]
    R = R_from_axis(np.array([0.3, 0.7, -1.0]))
    t = np.array([-30.0, 20.0, 120.0])
    res = renderer.render(K, [RenderObject("trocar", R, t, None, 1)])
    uv, _ = cv2.projectPoints(m.vertices, cv2.Rodrigues(R)[0], t, K, np.zeros(5))
    uv = uv.reshape(-1, 2)
    ys, xs = np.nonzero(res.inst == 1)
    # A pixel is inside iff its centre is: the extent is within a pixel of the vertices' extent.
    assert uv[:, 0].min() - 1e-6 <= xs.min() <= uv[:, 0].min() + 1.0
    assert uv[:, 0].max() - 1.0 <= xs.max() <= uv[:, 0].max() + 1e-6
    assert uv[:, 1].min() - 1e-6 <= ys.min() <= uv[:, 1].min() + 1.0
    assert uv[:, 1].max() - 1.0 <= ys.max() <= uv[:, 1].max() + 1e-6
    x, y, w, h = project_vertices_bbox(m.vertices, K, R, t)
    assert (x, y, x + w, y + h) == (
        int(np.floor(uv[:, 0].min())), int(np.floor(uv[:, 1].min())),
        int(np.ceil(uv[:, 0].max())), int(np.ceil(uv[:, 1].max())),
    )
    bx, by, bw, bh = project_vertices_bbox(m.vertices, K, R, t, integer=False)
    assert bx == pytest.approx(uv[:, 0].min()) and bw == pytest.approx(np.ptp(uv[:, 0]))
    cx, cy, cw, ch = project_vertices_bbox(m.vertices, K, R, np.array([-75.0, 0.0, 120.0]), (W, H), clip=True)
    assert cx == 0 and cw >= 0


def test_rgb_compositing_and_look(renderer):
    rng = np.random.default_rng(0)
    bg = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    R = R_from_axis(np.array([0.4, -0.2, -1.0]))
    t = np.array([0.0, 0.0, 40.0])
    res = renderer.render(K, [RenderObject("trocar", R, t, None, 1)], background=bg)
    assert res.rgb.dtype == np.uint8 and res.rgb.shape == (H, W, 3)
    empty = res.alpha == 0
    np.testing.assert_array_equal(res.rgb[empty], bg[empty])
    inner = ndimage.binary_erosion(res.inst == 1, iterations=2)
    assert np.allclose(res.alpha[inner], 1.0)
    # Anti-aliased edges: partial coverage only near the silhouette.
    partial = (res.alpha > 0) & (res.alpha < 1)
    assert partial.sum() > 50 and (partial & ~boundary(res.inst == 1)).sum() == 0
    # Dark bronze: red > green > blue on average, dark overall, with brighter highlights.
    col = res.rgb[inner].astype(float)
    mean = col.mean(0)
    assert mean[0] > mean[1] > mean[2] and mean.mean() < 140
    assert col.max() > 1.5 * mean.max()
    # Black background by default; a different light and material change the look.
    res_black = renderer.render(K, [RenderObject("trocar", R, t, None, 1)])
    assert (res_black.rgb[res_black.alpha == 0] == 0).all()
    res_blue = renderer.render(
        K, [RenderObject("trocar", R, t, Material(color=(0.2, 0.3, 0.8)), 1)], light=Light(color=(0.8, 0.9, 1.0))
    )
    blue = res_blue.rgb[inner].astype(float).mean(0)
    assert blue[2] > blue[0]
    np.testing.assert_array_equal(res_blue.inst, res.inst)  # shading never changes the masks


def test_clip_plane_cuts_the_instrument(renderer, meshes):
    rng = np.random.default_rng(5)
    R = R_from_axis(np.array([0.3, 0.2, -1.0]))
    t = np.array([0.0, 0.0, 90.0])
    Rt, tt = instrument_pose_through_trocar(R, t, rng, insertion_mm=8.0)
    plane = sclera_clip_plane(R, t)
    cut = renderer.render(K, [RenderObject("tool", Rt, tt, None, 1, plane)], full_masks=True)
    whole = renderer.render(K, [RenderObject("tool", Rt, tt, None, 1)])
    a, b = cut.inst == 1, whole.inst == 1
    assert 0 < a.sum() < b.sum() and (a & ~b).sum() == 0
    ys, xs = np.nonzero(a)
    z = cut.depth[ys, xs]
    pts = np.stack([(xs - K[0, 2]) / K[0, 0] * z, (ys - K[1, 2]) / K[1, 1] * z, z], 1)
    assert (pts @ plane[:3] + plane[3]).min() > -0.05  # all drawn points outside the eye
    np.testing.assert_array_equal(cut.masks_all(0), a)


def test_edge_cases_and_reuse(renderer):
    R = R_from_axis(np.array([0.0, 0.0, -1.0]))
    empty = renderer.render(K, [])
    assert empty.rgb.max() == 0 and empty.inst.max() == 0
    behind = renderer.render(K, [RenderObject("trocar", R, np.array([0.0, 0.0, -50.0]), None, 1)], full_masks=True)
    off = renderer.render(K, [RenderObject("trocar", R, np.array([500.0, 0.0, 100.0]), None, 1)])
    assert behind.inst.max() == 0 and off.inst.max() == 0 and not behind.masks_all(0).any()
    near = renderer.render(K, [RenderObject("trocar", R, np.array([0.0, 0.0, 1.2]), None, 1)])
    assert near.inst.max() == 1  # crosses the near plane: clipped, no crash
    # Same input, same output; a bigger frame grows the buffers, a smaller one still works.
    objs = [RenderObject("trocar", R_from_axis(np.array([0.3, 0.1, -1.0])), np.array([2.0, 1.0, 100.0]), None, 1)]
    a = renderer.render(K, objs)
    Kb = K.copy()
    Kb[:2, 2] += 200
    big = renderer.render(Kb, objs, width=W + 400, height=H + 400)
    b = renderer.render(K, objs)
    np.testing.assert_array_equal(a.rgb, b.rgb)
    np.testing.assert_array_equal(a.inst, b.inst)
    np.testing.assert_array_equal(big.inst[200 : 200 + H, 200 : 200 + W], a.inst)


def test_reusing_a_result_gives_the_same_frame(renderer):
    rng = np.random.default_rng(2)
    bg = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    frames = []
    for _ in range(3):
        objs = [
            RenderObject("trocar", R_from_axis(rng.normal(size=3) * 0.4 + [0, 0, -1]),
                         np.array([rng.uniform(-40, 40), rng.uniform(-30, 30), rng.uniform(60, 160)]), None, i + 1)
            for i in range(3)
        ]
        frames.append(objs)
    prev = renderer.render(K, frames[0], full_masks=True)
    for objs, background in ((frames[1], None), (frames[2], bg), (frames[0], None)):
        fresh = renderer.render(K, objs, background=background, full_masks=True)
        reused = renderer.render(K, objs, background=background, full_masks=True, out=prev)
        assert reused is prev
        for name in ("rgb", "alpha", "inst", "depth"):
            np.testing.assert_array_equal(getattr(reused, name), getattr(fresh, name))
        for m1, m2 in zip(reused.full_masks, fresh.full_masks):
            np.testing.assert_array_equal(m1, m2)


def test_bad_input_raises(renderer):
    R, t = np.eye(3), np.array([0.0, 0.0, 100.0])
    with pytest.raises(TrocarposeError, match="unknown mesh key"):
        renderer.render(K, [RenderObject("nope", R, t)])
    with pytest.raises(TrocarposeError, match="3x3"):
        renderer.render(np.eye(2), [])
    with pytest.raises(TrocarposeError, match="background"):
        renderer.render(K, [], background=np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(TrocarposeError, match="twice"):
        renderer.render(K, [RenderObject("trocar", R, t, None, 1), RenderObject("trocar", R, t, None, 1)])
    with pytest.raises(TrocarposeError, match="NaN"):
        renderer.render(K, [RenderObject("trocar", R, np.array([0.0, np.nan, 1.0]))])
    with pytest.raises(TrocarposeError, match="inst_id"):
        renderer.render(K, [RenderObject("trocar", R, t, None, 0)])
    res = renderer.render(K, [RenderObject("trocar", R, t)])
    with pytest.raises(TrocarposeError, match="full_masks"):
        res.masks_all(0)
    with pytest.raises(TrocarposeError, match="supersample"):
        Renderer(64, 64, supersample=2)


def test_clear_error_when_no_egl_context():
    with pytest.raises(TrocarposeError) as exc:
        Renderer(64, 64, backend="no-such-backend")
    msg = str(exc.value)
    assert "could not create an OpenGL context" in msg and EGL_PACKAGES in msg
    assert "\n" not in msg
    assert "apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri" in egl_error_message("libEGL.so.1: not found")


def test_silhouette_count_all_counts_beyond_the_border(renderer, meshes):
    """BOP's px_count_all of a trocar cut by the image edge: the whole silhouette (ray-cast on a
    canvas that covers it all), not the sliver inside the image."""
    from trocarpose.render import silhouette_count_all

    m = meshes["trocar"]
    R = R_from_axis(np.array([0.3, -0.2, -1.0]))
    for u_centre in (-2.0, 8.0):  # most of it, then a third of it, left of the image
        z = 60.0
        t = np.array([(u_centre - K[0, 2]) * z / K[0, 0], 0.0, z])
        box = project_vertices_bbox(m.vertices, K, R, t)
        inst, full = renderer.render_masks(K, [RenderObject("trocar", R, t, inst_id=1)])
        n_in = int(full[0].sum())
        n_all = silhouette_count_all(renderer, K, RenderObject("trocar", R, t), box, W, H, n_in)
        # the oracle: the same camera shifted so that the whole trocar is in view
        Ks = K.copy()
        Ks[0, 2] += 100.0
        ref, _ = ray_cast([(1, m, R, t)], Ks, W, H, cast_box(m, Ks, R, t))
        assert 0 < n_in < 0.6 * n_all
        assert abs(n_all - int((ref == 1).sum())) <= 0.03 * n_all
    inside_t = np.array([0.0, 0.0, 60.0])
    box = project_vertices_bbox(m.vertices, K, R, inside_t)
    assert silhouette_count_all(renderer, K, RenderObject("trocar", R, inside_t), box, W, H, 1234) == 1234
