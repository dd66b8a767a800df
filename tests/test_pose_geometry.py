"""Pose-stage geometry: crops, positional encoding, allocentric frames, translation coding,
codebook matching with kNN restriction, silhouette refinement, InfoNCE positives."""

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from trocarpose.camera import Camera
from trocarpose.geometry import R_from_axis, angle_between_deg, spacing_stats_deg
from trocarpose.pose.allocentric import allo_to_ego_axis, allo_to_ego_R, ego_to_allo_axis, ego_to_allo_R, ray_rotation
from trocarpose.pose.codebook import CodebookMatcher, build_codebook, n_for_spacing, neighbor_table
from trocarpose.pose.crop import CropBox, crop_box_from_bbox, positional_encoding, ray_direction, warp_crop
from trocarpose.pose.refine import refine_silhouette, revolution_profile, ring_points, silhouette, silhouette_box, soft_iou
from trocarpose.pose.translation import decode_translation, encode_translation, translation_sigma
from trocarpose.trocar.model import make_trocar_mesh

RNG = np.random.default_rng(7)
CAM = Camera.default()


def test_crop_affine_matches_cropped_camera_and_to_full():
    box = CropBox(812.3, 140.7, 57.0, 64)
    p = np.array([[3.0, -2.0, 120.0], [-1.0, 1.0, 150.0]])
    uv_full = CAM.project(p)
    A = box.affine()
    uv_crop = uv_full @ A[:, :2].T + A[:, 2]
    np.testing.assert_allclose(box.camera(CAM).project(p), uv_crop, atol=1e-9)
    np.testing.assert_allclose(box.to_full(uv_crop), uv_full, atol=1e-9)
    # the crop centre pixel ((N-1)/2) maps to the box centre
    np.testing.assert_allclose(box.to_full(np.array([31.5, 31.5])), [box.cu, box.cv], atol=1e-12)


def test_warp_crop_samples_the_right_pixels():
    img = np.zeros((960, 1280), np.float32)
    img[500, 700] = 1.0
    box = crop_box_from_bbox(np.array([690.0, 490.0, 20.0, 20.0]), 64, context=2.0)  # side 40 -> 1.6x zoom
    c = warp_crop(img, box)
    peak = np.array(np.unravel_index(np.argmax(c), c.shape))[::-1].astype(float)
    expected = box.affine() @ np.array([700.0, 500.0, 1.0])
    assert np.abs(peak - expected).max() <= 0.5 + 1e-9


def test_positional_encoding_is_normalised_camera_coordinates():
    cam = Camera(K=np.array([[1000.0, 0, 640.0], [0, 1010.0, 470.0], [0, 0, 1]]), width=1280, height=960,
                 dist=np.array([-0.1, 0.02, 0.001, 0.0005, 0.0]))
    box = CropBox(200.0, 800.0, 48.0, 16)
    pe = positional_encoding(cam, box)
    uv = box.to_full(np.array([5.0, 11.0]))
    xy = cv2.undistortPoints(uv.reshape(1, 1, 2), cam.K, cam.dist).ravel()
    np.testing.assert_allclose(pe[:, 11, 5], xy, atol=1e-6)
    pe0 = positional_encoding(cam.undistorted(), box)
    np.testing.assert_allclose(pe0[:, 11, 5], [(uv[0] - 640) / 1000, (uv[1] - 470) / 1010], atol=1e-6)


def test_allocentric_round_trip_and_ray_frame():
    rays = ray_direction(CAM, RNG.uniform([0, 0], [1280, 960], (20, 2)))
    Rr = ray_rotation(rays)
    np.testing.assert_allclose(Rr[:, :, 2], rays, atol=1e-12)  # e_z -> the ray
    axes = Rotation.random(20, random_state=3).as_matrix()[:, :, 2]
    for a, r in zip(axes, rays):
        np.testing.assert_allclose(allo_to_ego_axis(ego_to_allo_axis(a, r), r), a, atol=1e-12)
        # an object seen head-on along its ray has allocentric axis -e_z
        np.testing.assert_allclose(ego_to_allo_axis(-r, r), [0, 0, -1], atol=1e-12)
    Rs = Rotation.random(20, random_state=4).as_matrix()
    back = allo_to_ego_R(ego_to_allo_R(Rs, rays), rays)
    np.testing.assert_allclose(back, Rs, atol=1e-12)
    # the centre ray is the optical axis: allocentric == egocentric
    np.testing.assert_allclose(ego_to_allo_axis(axes[0], np.array([0, 0, 1.0])), axes[0], atol=1e-12)


@pytest.mark.parametrize("dist", [None, np.array([-0.12, 0.03, 0.0008, -0.0004, 0.0])])
def test_translation_decoding_inverts_encoding(dist):
    cam = CAM if dist is None else Camera(K=CAM.K, width=1280, height=960, dist=dist)
    for _ in range(50):
        t = cam.unproject(RNG.uniform([50, 50], [1230, 910])[None], RNG.uniform(40, 200))[0]
        box = CropBox(*(cam.project(t[None])[0] + RNG.uniform(-8, 8, 2)), RNG.uniform(24, 120), 64)
        d = encode_translation(t, cam, box)
        back = decode_translation(d, cam, box)
        tol = 1e-6 if dist is None else 1e-4  # undistortPoints is iterative
        assert np.abs(back - t).max() < tol
    # zoom invariance: the same object seen through a 2x larger crop keeps its depth code up to log 2
    box = CropBox(640.0, 480.0, 40.0, 64)
    t = np.array([0.0, 0.0, 100.0])
    d1 = encode_translation(t, CAM, box)
    d2 = encode_translation(t * 2.0, CAM, CropBox(640.0, 480.0, 20.0, 64))
    assert abs(d1[2] - d2[2]) < 1e-12


def test_translation_sigma_matches_monte_carlo_through_decoding():
    # The delta-method propagation against sampling (δx, δy, δz) and decoding each sample.
    cam = Camera.default()
    box = CropBox(900.0, 250.0, 44.0, 48)
    delta = np.array([0.03, -0.05, 0.2])
    sig = np.array([0.01, 0.02, 0.03])
    t = decode_translation(delta, cam, box)
    rng = np.random.default_rng(0)
    samples = np.array([decode_translation(delta + sig * rng.standard_normal(3), cam, box) for _ in range(20000)])
    np.testing.assert_allclose(translation_sigma(sig, t, cam, box), samples.std(axis=0), rtol=0.03)
    assert np.all(translation_sigma(np.zeros(3), t, cam, box) == 0.0)


def test_codebook_cap_spacing_and_knn_restriction():
    n = n_for_spacing(3.0, 120.0)
    dirs = build_codebook("s2", n, 120.0, (0, 0, -1))
    assert np.all(angle_between_deg(dirs, [0, 0, -1]) <= 120.0 + 1e-9)
    mean, _ = spacing_stats_deg(dirs)
    assert 2.6 < mean < 3.4
    # embeddings: a fixed random smooth map of the direction (so the matcher is exercised as-is)
    W = np.random.default_rng(0).normal(size=(3, 16))
    emb = np.concatenate([dirs @ W, np.cos(3 * dirs @ W)], axis=1)
    m = CodebookMatcher("s2", dirs, emb, neighbor_table("s2", dirs, 12))
    truth = 77
    res = m.match(emb[truth])
    assert res.index == truth and res.similarity > 0.9999
    assert angle_between_deg(res.orientation, dirs[truth]) < 1.0
    # restricted to the 30 entries nearest a prior far from the truth: the best match stays there
    prior = R_from_axis(dirs[truth]) @ np.array([np.sin(0.8), 0, np.cos(0.8)])  # ~46° away
    cand = m.candidates_near(prior, 30)
    assert len(cand) == 30 and truth not in cand
    r2 = m.match(emb[truth], cand)
    assert r2.index in cand
    assert np.all(angle_between_deg(dirs[cand], prior) <= np.sort(angle_between_deg(dirs, prior))[29] + 1e-9)


def test_so3_codebook_matching():
    Rs = build_codebook("so3", 3000)
    q = Rotation.from_matrix(Rs).as_quat()
    m = CodebookMatcher("so3", Rs, q * np.where(q[:, 3:] < 0, -1, 1), neighbor_table("so3", Rs, 8))
    res = m.match(m.embeddings[123])
    assert res.index == 123
    np.testing.assert_allclose(res.orientation.T @ res.orientation, np.eye(3), atol=1e-9)


def test_so3_tta_maps_rotations_and_knn_keeps_every_roll():
    from trocarpose.geometry import RotationKNN, so3_knn
    from trocarpose.pose.tta import MODES, act_on_rotations, is_proper, modes_for, rotation_entry_maps

    Rs = build_codebook("so3", 6000)
    q = Rotation.from_matrix(Rs).as_quat()
    m = CodebookMatcher("so3", Rs, q * np.where(q[:, 3:] < 0, -1, 1), neighbor_table("so3", Rs, 8))
    spacing = m.spacing
    # the proper D4 elements are rotations about the optical axis, and each entry maps to the entry
    # nearest G R (within a spacing or so), checked against scipy
    assert modes_for("so3") == ["none", "rot4"] and all(is_proper(v) for v in MODES["rot4"])
    maps = rotation_entry_maps(Rs, m.rknn, MODES["rot4"])
    for v, mp in zip(MODES["rot4"], maps):
        G = act_on_rotations(np.eye(3), v)
        assert abs(np.linalg.det(G) - 1.0) < 1e-12 and np.allclose(G[:, 2], [0, 0, 1])
        err = np.degrees((Rotation.from_matrix(G @ Rs).inv() * Rotation.from_matrix(Rs[mp])).magnitude())
        assert np.median(err) < spacing and err.max() < 1.5 * spacing
    with pytest.raises(ValueError, match="mirrors the crop"):
        rotation_entry_maps(Rs, m.rknn, MODES["flip4"])
    # RotationKNN agrees with a brute-force geodesic search
    kn = RotationKNN(Rs)
    for R in Rotation.random(5, random_state=3).as_matrix():
        a, i = kn.query(R, 6)
        a2, i2 = so3_knn(Rs, R, 6)
        assert set(i) == set(i2) and np.allclose(np.sort(a), np.sort(a2), atol=1e-6)
    np.testing.assert_array_equal(np.sort(neighbor_table("so3", Rs[:500], 5), axis=1),
                                  np.sort([so3_knn(Rs[:500], R, 5)[1] for R in Rs[:500]], axis=1))
    # an axis prior keeps every roll about that axis (the k nearest axes carry ~k random rolls)
    truth = Rotation.from_euler("zyx", [37, 20, 0], degrees=True).as_matrix()
    cand = m.candidates_near(truth[:, 2], 25)
    ang = np.degrees((Rotation.from_matrix(Rs[cand]).inv() * Rotation.from_matrix(truth)).magnitude())
    assert ang.min() < spacing
    # two equally good modes at one axis, rolled 180° apart, are two modes for the margin
    best = int(np.argmin(np.degrees((Rotation.from_matrix(Rs).inv() * Rotation.from_matrix(truth)).magnitude())))
    other = int(np.argmin(np.degrees((Rotation.from_matrix(Rs).inv()
                                      * Rotation.from_matrix(truth @ Rotation.from_euler("z", 180, degrees=True).as_matrix())).magnitude())))
    sims = np.zeros(len(Rs))
    sims[best], sims[other] = 0.9, 0.89
    assert m.mode_margin(sims, best) == pytest.approx(0.01)


def test_so3_codebook_spacing_is_what_was_asked():
    from trocarpose.pose.codebook import spacing_deg
    from trocarpose.pose.train import _codebook_entries

    n = _codebook_entries("so3", 8.0, 180.0)
    assert spacing_deg("so3", build_codebook("so3", n)) == pytest.approx(8.0, rel=0.15)  # was 1.6x coarser


@pytest.fixture(scope="module")
def ring():
    return ring_points(revolution_profile(make_trocar_mesh(sections=32).vertices))


def test_refinement_converges_from_a_perturbed_pose(ring):
    box = CropBox(700.0, 420.0, 48.0, 64)
    K = box.camera(CAM).K
    t_true = CAM.unproject(np.array([[701.0, 421.0]]), 130.0)[0]
    a_true = np.array([0.3, -0.2, -0.93])
    a_true /= np.linalg.norm(a_true)
    target = silhouette(ring, t_true, a_true, K, 64, supersample=8)  # exact coverage as the mask
    assert target.sum() > 100
    rng = np.random.default_rng(1)
    for _ in range(5):
        # perturb by ~1.5 crop px, 3 % depth and ~4° of axis
        uv = box.camera(CAM).project(t_true[None])[0] + rng.uniform(-1.5, 1.5, 2)
        t0 = box.camera(CAM).unproject(uv[None], t_true[2] * np.exp(rng.uniform(-0.03, 0.03)))[0]
        a0 = R_from_axis(a_true) @ np.array([np.sin(0.07), 0, np.cos(0.07)])
        res = refine_silhouette(target, K, ring, t0, a0, dof=5)
        assert res.iou > res.iou_before and res.iou > 0.98
        # x, y to 0.1 mm (a crop pixel is 0.09 mm here) and depth to 1 % (0.1 px of contour)
        assert np.abs(res.t[:2] - t_true[:2]).max() < 0.1
        assert abs(res.t[2] - t_true[2]) < 0.01 * t_true[2]
        assert angle_between_deg(res.axis, a_true) < 0.75 * angle_between_deg(a0, a_true)  # weak cue at 27 px


def test_silhouette_matches_projected_mesh(ring):
    mesh = make_trocar_mesh(sections=64)
    t = np.array([2.0, -1.0, 60.0])
    a = np.array([0.0, 0.5, -0.866])
    K = np.array([[2000.0, 0, 100.0], [0, 2000.0, 150.0], [0, 0, 1.0]])
    s = silhouette(ring, t, a, K, 256)
    uv = (mesh.vertices @ R_from_axis(a).T + t) @ K.T
    uv = uv[:, :2] / uv[:, 2:]
    ref = np.zeros((256, 256), np.uint8)
    cv2.fillConvexPoly(ref, cv2.convexHull(np.round(uv).astype(np.int32)), 1)
    assert soft_iou(s, ref.astype(np.float32)) > 0.97
    # the coverage map's area is the polygon's area (no anti-aliasing bias)
    assert abs(s.sum() - cv2.contourArea(cv2.convexHull(uv.astype(np.float32)))) < 0.01 * s.sum()


def test_infonce_positives_and_loss():
    torch = pytest.importorskip("torch")
    from trocarpose.pose.losses import multi_positive_infonce, positives_mask

    dirs = torch.as_tensor(build_codebook("s2", 800, 90.0), dtype=torch.float32)
    target = torch.nn.functional.normalize(torch.tensor([[0.1, 0.2, -1.0], [0.0, 0.0, -1.0]]), dim=1)
    pos = positives_mask(target, dirs, 8.0)
    ang = torch.rad2deg(torch.arccos((target @ dirs.T).clamp(-1, 1)))
    assert torch.equal(pos, (ang <= 8.0) | (ang == ang.min(dim=1, keepdim=True).values))
    assert pos.sum(dim=1).min() >= 3
    tiny = positives_mask(target, dirs, 1e-3)
    assert torch.equal(tiny.sum(dim=1), torch.ones(2, dtype=torch.long))  # the nearest always counts
    emb = torch.nn.functional.normalize(torch.randn(800, 16, generator=torch.Generator().manual_seed(0)), dim=1)
    good = emb[ang.argmin(dim=1)]
    bad = emb[ang.argmax(dim=1)]
    assert multi_positive_infonce(good, emb, pos, 0.07) < multi_positive_infonce(bad, emb, pos, 0.07)


def test_silhouette_box_matches_the_projected_mesh_extent():
    # Independent path: every vertex of the hub mesh projected with cv2.projectPoints (with lens
    # distortion); the box spans the vertex extent less one pixel (BOP's pixel-index convention).
    mesh = make_trocar_mesh(sections=96)
    ring = ring_points(revolution_profile(mesh.vertices))
    cam = Camera(K=CAM.K, width=1280, height=960, dist=np.array([-0.1, 0.02, 0.0005, -0.0003, 0.0]))
    for _ in range(10):
        a = RNG.normal(size=3)
        a[2] = -abs(a[2]) - 0.3
        a /= np.linalg.norm(a)
        t = cam.unproject(RNG.uniform([200, 150], [1080, 810])[None], RNG.uniform(60, 190))[0]
        R = R_from_axis(a)
        uv, _ = cv2.projectPoints(mesh.vertices @ R.T, np.zeros(3), t, cam.K, cam.dist)
        uv = uv.reshape(-1, 2)
        lo, hi = uv.min(0), uv.max(0)
        box = silhouette_box(ring, t, a, cam)
        np.testing.assert_allclose(box[:2] + box[2:] / 2, (lo + hi) / 2, atol=0.15)
        np.testing.assert_allclose(box[2:], hi - lo - 1.0, atol=0.3)
        big = silhouette_box(ring, t, a, cam, log_scale=np.log(1.5))
        np.testing.assert_allclose(big[2:], 1.5 * box[2:])


@pytest.mark.parametrize("theta", [1e-7, 1.76e-6, 1e-5, 1e-4, 1e-3])
def test_R_from_axis_stays_a_rotation_next_to_minus_z(theta):
    a = np.array([np.sin(theta) * np.cos(0.3), np.sin(theta) * np.sin(0.3), -np.cos(theta)])
    R = R_from_axis(a)
    assert np.abs(R @ R.T - np.eye(3)).max() < 1e-12 and np.linalg.det(R) == pytest.approx(1.0)
    assert np.allclose(R[:, 2], a, atol=1e-12)


def test_codebook_margin_of_a_knn_search_sees_the_other_modes():
    # The k nearest entries of the previous axis are one mode: the margin is then taken against
    # the whole codebook, so a better mode elsewhere gives a negative margin (low confidence).
    axes = build_codebook("s2", 2000)
    m = CodebookMatcher("s2", axes, axes.copy(), neighbor_table("s2", axes, 8))
    here = m.candidates_near(np.array([0.0, 0.6, -0.8]), 5)
    q = axes[m.candidates_near(np.array([0.9, 0.3, -0.3]), 1)[0]]  # the image says: over there
    sims = m.similarities(q[None])[0]
    match = m.match_similarities(sims, here)
    assert match.index in here and match.margin < -0.3
    far = axes @ axes[match.index] < np.cos(np.radians(10.0))
    assert match.margin == pytest.approx(sims[match.index] - sims[far].max())
    good = m.match_similarities(m.similarities(axes[here[0]][None])[0], here)
    assert good.margin > 0


def test_positives_of_a_symmetric_object_are_those_of_every_equivalent_pose():
    """symmetric_positives: the entries near R S for any symmetry S, compared with the angles to
    every equivalent target computed with scipy (s2: axes of a spool turned over; so3: 4-fold)."""
    torch = pytest.importorskip("torch")
    from scipy.spatial.transform import Rotation

    from trocarpose.pose.losses import symmetric_positives

    rng = np.random.default_rng(3)
    R = Rotation.random(4, random_state=rng).as_matrix()
    flip = np.stack([np.eye(3), np.diag([1.0, -1.0, -1.0])])
    for cap in (180.0, 100.0):  # a capped book (as trained) holds the axis, maybe not its upside-down twin
        dirs = build_codebook("s2", 2000, cap)
        pos = symmetric_positives(torch.as_tensor(R), torch.as_tensor(flip), torch.as_tensor(dirs), 9.0, "s2").numpy()
        for b in range(4):
            ang = np.degrees(np.arccos(np.clip(np.stack([dirs @ R[b][:, 2], dirs @ -R[b][:, 2]]), -1, 1)))
            want = ang.min(axis=0) <= 9.0
            want[ang.min(axis=0).argmin()] = True  # the entry nearest either reading, only
            np.testing.assert_array_equal(pos[b], want)
            assert np.all(ang.min(axis=0)[pos[b]] <= max(9.0, ang.min()))  # nothing far from both
    four = Rotation.from_euler("z", [[0], [90], [180], [270]], degrees=True).as_matrix()
    book = build_codebook("so3", 3000)
    pos = symmetric_positives(torch.as_tensor(R), torch.as_tensor(four), torch.as_tensor(book), 20.0, "so3").numpy()
    for b in range(4):
        geo = np.stack([Rotation.from_matrix(np.swapaxes(R[b] @ S, 0, 1)[None] @ book).magnitude() for S in four])
        want = np.degrees(geo).min(axis=0) <= 20.0 + 1e-9
        want[geo.min(axis=0).argmin()] = True
        np.testing.assert_array_equal(pos[b], want)


@pytest.mark.parametrize("mode", ["s2", "so3"])
def test_a_look_alike_reading_is_one_mode_for_the_margin_and_the_spread(mode):
    """An image of a spool with equal ends matches its axis and the axis upside down equally: with
    the symmetry stated that is one reading (a clear margin, a small spread); without it, two
    rival modes (no margin, a spread of about 90°)."""
    from trocarpose.geometry.symmetry import make_symmetry

    flip = np.diag([1.0, -1.0, -1.0])
    sym = make_symmetry([flip], continuous_z=(mode == "s2"))
    entries = build_codebook(mode, 2000, 180.0) if mode == "s2" else build_codebook(mode, 20000)
    feats = entries if mode == "s2" else entries.reshape(-1, 9)
    a = entries[17]

    def angle(x):  # [deg] of every entry from x (geodesic for so3), computed with scipy
        if mode == "s2":
            return np.degrees(np.arccos(np.clip(entries @ x, -1, 1)))
        return np.degrees((Rotation.from_matrix(entries).inv() * Rotation.from_matrix(x)).magnitude())

    b = entries[np.argmin(angle(a @ flip if mode == "so3" else -a))]  # the entry nearest its look-alike reading
    # a peaked similarity around both readings, a little higher at a
    w = 4.0 if mode == "s2" else 6.0
    sims = np.maximum(np.exp(-(angle(a) / w) ** 2), 0.99 * np.exp(-(angle(b) / w) ** 2))
    nb = neighbor_table(mode, entries, 8)
    plain = CodebookMatcher(mode, entries, feats, nb).match_similarities(sims)
    stated = CodebookMatcher(mode, entries, feats, nb, symmetry=sym).match_similarities(sims)
    assert plain.margin < 0.05 and stated.margin > 0.2
    assert plain.spread_deg > 45 and stated.spread_deg < 15
    np.testing.assert_allclose(stated.orientation, plain.orientation)  # the reading itself is the same


def test_an_axis_outside_the_cap_is_searched_by_its_upside_down_twin_too():
    """A track of a part that turns over may hold the reading outside the s2 codebook's cap; its
    twin (the axis upside down) is inside: the restricted search and the prior reach it."""
    from trocarpose.geometry.symmetry import make_symmetry

    book = build_codebook("s2", 2000, 80.0)  # about -z
    m = CodebookMatcher("s2", book, book.copy(), neighbor_table("s2", book, 8),
                        symmetry=make_symmetry([np.diag([1.0, -1.0, -1.0])], continuous_z=True))
    plain = CodebookMatcher("s2", book, book.copy(), neighbor_table("s2", book, 8))
    out = np.array([np.sin(np.radians(30.0)), 0.0, np.cos(np.radians(30.0))])  # 30° from +z: outside
    near, either = plain.candidates_near(out, 16), m.candidates_near(out, 16)
    assert np.degrees(np.arccos(np.clip(book[near] @ -out, -1, 1))).min() > 30  # rim entries only
    assert np.degrees(np.arccos(np.clip(book[either] @ -out, -1, 1))).min() < 3  # the twin's
    # and the temporal prior: each entry's angle to the nearer of the axis and its twin
    np.testing.assert_allclose(m.prior_angles(out), np.arccos(np.clip(np.abs(book @ out), -1, 1)))
    np.testing.assert_allclose(plain.prior_angles(out), np.arccos(np.clip(book @ out, -1, 1)))
