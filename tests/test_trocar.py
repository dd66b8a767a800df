"""Trocar model, instrument, CAD loading and BOP model files."""

import json

import numpy as np
import pytest
import trimesh
from scipy.spatial.distance import pdist

from trocarpose.errors import TrocarposeError
from trocarpose.geometry import R_from_axis
from trocarpose.trocar import (
    TROCAR_23G,
    TrocarDims,
    instrument_pose_through_trocar,
    load_cad,
    make_instrument_mesh,
    make_trocar_mesh,
    read_bop_model,
    read_models_info,
    sclera_clip_plane,
    trocar_keypoints,
    write_bop_models,
)


@pytest.fixture(scope="module")
def trocar():
    return make_trocar_mesh()


def _surface_distance(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """Distance from each point to the mesh surface, brute force over all triangles."""
    tri = mesh.triangles
    T = np.repeat(tri[None], len(points), 0).reshape(-1, 3, 3)
    Q = np.repeat(points, len(tri), 0)
    cp = trimesh.triangles.closest_point(T, Q)
    return np.linalg.norm(cp - Q, axis=1).reshape(len(points), -1).min(axis=1)


def test_default_dims_are_the_23g_hub():
    d = TROCAR_23G
    assert (d.outer_radius, d.lumen_radius, d.body_height, d.flange_height) == (1.215, 0.68, 1.2725, 0.4947)
    assert d.height == pytest.approx(1.7672)
    assert d.lumen_radius < d.waist_radius < d.outer_radius


@pytest.mark.parametrize("sections", [64, 32])
def test_mesh_is_watertight_with_the_right_extent(sections):
    m = make_trocar_mesh(sections=sections)
    assert m.is_watertight and m.is_winding_consistent
    assert m.volume > 0  # outward normals
    assert m.euler_number == 0  # a torus-like solid: the lumen goes through
    lo, hi = m.bounds
    np.testing.assert_allclose([lo[2], hi[2]], [0.0, TROCAR_23G.height], atol=1e-9)
    r = np.linalg.norm(m.vertices[:, :2], axis=1)
    assert r.max() == pytest.approx(1.215, abs=1e-9)
    assert r.min() == pytest.approx(0.68, abs=1e-9)
    # The waist is narrower than the collar and the flange: a spool.
    mid = np.abs(m.vertices[:, 2] - 0.5 * (0.25 + TROCAR_23G.body_height)) < 0.1
    assert r[mid].max() < 1.1


def test_lumen_is_open(trocar):
    origins = np.array([[0.0, 0.0, -5.0], [0.66, 0.0, -5.0], [0.0, -0.66, -5.0], [1.0, 0.0, -5.0]])
    hits = trocar.ray.intersects_any(origins, np.tile([0.0, 0.0, 1.0], (4, 1)))
    assert hits.tolist() == [False, False, False, True]


def test_keypoints_on_surface_and_stable(trocar):
    kp = trocar_keypoints()
    names = list(kp)
    assert names[:4] == ["top_outer_0deg", "top_outer_90deg", "top_outer_180deg", "top_outer_270deg"]
    assert names[-2:] == ["base_center", "top_center"]
    assert len(names) == 18 and len(set(names)) == 18
    pts = np.array(list(kp.values()))
    assert np.linalg.matrix_rank(pts - pts.mean(0), tol=1e-6) == 3  # not coplanar
    surf = np.array([v for k, v in kp.items() if not k.endswith("center")])
    assert _surface_distance(trocar, surf).max() < 1e-6
    np.testing.assert_allclose(kp["top_center"], [0, 0, TROCAR_23G.height])
    np.testing.assert_allclose(kp["top_outer_90deg"][:2], [0, 1.215 - TROCAR_23G.edge_round], atol=1e-12)


def test_bad_dims_raise():
    with pytest.raises(TrocarposeError, match="lumen_radius"):
        make_trocar_mesh(TrocarDims(lumen_radius=1.3))
    with pytest.raises(TrocarposeError, match="body_height"):
        TrocarDims(body_height=float("nan")).validate()
    with pytest.raises(TrocarposeError, match="sections"):
        make_trocar_mesh(sections=3)


def test_instrument_mesh():
    m = make_instrument_mesh(diameter=0.6, length=30.0)
    assert m.is_watertight and m.volume > 0
    lo, hi = m.bounds
    np.testing.assert_allclose(lo, [-0.3, -0.3, 0.0], atol=1e-9)
    np.testing.assert_allclose(hi, [0.3, 0.3, 30.0], atol=1e-9)
    with pytest.raises(TrocarposeError):
        make_instrument_mesh(diameter=-1)


def test_instrument_passes_through_the_lumen():
    rng = np.random.default_rng(7)
    d = TROCAR_23G
    R_tr = R_from_axis(np.array([0.3, -0.4, -1.0]))
    t_tr = np.array([5.0, -3.0, 140.0])
    for _ in range(200):
        R, t = instrument_pose_through_trocar(R_tr, t_tr, rng, max_misalignment_deg=5.0, insertion_mm=(2.0, 10.0))
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        # Tool pose in the trocar's frame.
        R_rel = R_tr.T @ R
        tip = R_tr.T @ (t - t_tr)
        axis = R_rel[:, 2]
        assert np.degrees(np.arccos(np.clip(axis[2], -1, 1))) <= 5.0 + 1e-9
        assert -10.0 - 1e-9 <= tip[2] <= -2.0 + 1e-9  # tip inside the eye
        # The shaft's axis over the hub height stays within lumen_radius - tool radius.
        lam = (np.linspace(0.0, d.height, 20) - tip[2]) / axis[2]
        pts = tip[None] + lam[:, None] * axis[None]
        assert np.linalg.norm(pts[:, :2], axis=1).max() <= d.lumen_radius - 0.3 + 1e-9
    # Fixed insertion and no misalignment: coaxial, tip exactly at -insertion.
    R, t = instrument_pose_through_trocar(np.eye(3), np.zeros(3), rng, max_misalignment_deg=0.0, insertion_mm=4.0)
    np.testing.assert_allclose(R[:, 2], [0, 0, 1], atol=1e-12)
    assert t[2] == pytest.approx(-4.0)


def test_sclera_clip_plane():
    R = R_from_axis(np.array([0.2, 0.1, -1.0]))
    t = np.array([1.0, 2.0, 100.0])
    n_d = sclera_clip_plane(R, t)
    assert n_d[:3] @ t + n_d[3] == pytest.approx(0.0)
    outside = t + 3.0 * R[:, 2]
    assert n_d[:3] @ outside + n_d[3] == pytest.approx(3.0)


@pytest.mark.parametrize("suffix", [".stl", ".obj", ".ply"])
def test_load_cad_round_trip(tmp_path, trocar, suffix):
    p = tmp_path / f"model{suffix}"
    trocar.export(p)
    m = load_cad(p)
    np.testing.assert_allclose(m.bounds, trocar.bounds, atol=1e-5)
    assert m.volume == pytest.approx(trocar.volume, rel=1e-4)
    metres = tmp_path / f"model_m{suffix}"
    trocar.copy().apply_scale(0.001).export(metres)  # the same model in metres
    with pytest.raises(TrocarposeError, match=r"mm across after scaling by 1, not a trocar's size .*--cad-scale 1000"):
        load_cad(metres)
    m2 = load_cad(metres, scale=1000.0)
    np.testing.assert_allclose(m2.bounds, trocar.bounds, rtol=1e-5, atol=1e-3)


def test_cad_frame_winding_and_extent(tmp_path, trocar):
    from trocarpose.trocar import HubExtent, frame_note

    # a file wound inside out is turned right (BOP tools shade by the normals)
    inverted = trocar.copy()
    inverted.invert()
    assert inverted.volume < 0
    inverted.export(tmp_path / "inv.ply")
    m = load_cad(tmp_path / "inv.ply")
    assert m.volume == pytest.approx(trocar.volume, rel=1e-4)
    # the model frame: origin at the base's centre; a model centred at mid-height is said
    assert frame_note(trocar) is None
    mid = trocar.copy().apply_translation([0.0, 0.0, -0.88])
    assert "lowest point is at z = -0.88 mm, not 0" in frame_note(mid, "mid.stl")
    side = trocar.copy().apply_translation([0.5, 0.0, 0.0])
    assert "not on the z-axis" in frame_note(side)
    # what the scene layout reads, like TrocarDims: the 23G hub's own, a 3x port's, no lumen in a solid
    e = HubExtent.of_mesh(trocar)
    assert e.height == pytest.approx(TROCAR_23G.height) and e.max_radius == pytest.approx(TROCAR_23G.max_radius)
    assert e.lumen_radius == pytest.approx(TROCAR_23G.lumen_radius, abs=0.005)
    big = HubExtent.of_mesh(trocar.copy().apply_scale(3.0))
    assert big.max_radius == pytest.approx(3 * TROCAR_23G.max_radius) and big.height == pytest.approx(3 * TROCAR_23G.height)
    assert HubExtent.of_mesh(trimesh.creation.cylinder(radius=1.0, height=2.0)).lumen_radius == 0.0
    # the channel is measured to the lumen's edges (a hexagonal hole's clearance is its apothem),
    # and a tube beside the axis has none (the axis does not run through it)
    hexa = trimesh.creation.annulus(r_min=0.34, r_max=1.0, height=2.0, sections=6)
    assert HubExtent.of_mesh(hexa).lumen_radius == pytest.approx(0.34 * np.cos(np.pi / 6), rel=1e-9)
    beside = trimesh.creation.annulus(r_min=0.5, r_max=1.0, height=2.0).apply_translation([2.0, 0.0, 0.0])
    assert HubExtent.of_mesh(beside).lumen_radius == 0.0
    # a face standing in a plane through the axis (a ring made of two half shells) covers no point
    ring = trimesh.creation.annulus(r_min=0.4, r_max=1.0, height=2.0, sections=64)
    wall = trimesh.Trimesh([[0.4, 0, 0], [1.0, 0, 0], [1.0, 0, 2.0], [0.4, 0, 2.0]], [[0, 1, 2], [0, 2, 3]])
    both = trimesh.util.concatenate([ring, wall])
    assert HubExtent.of_mesh(both).lumen_radius == pytest.approx(0.4 * np.cos(np.pi / 64), rel=1e-6)


def test_load_cad_errors(tmp_path):
    with pytest.raises(TrocarposeError, match="not found"):
        load_cad(tmp_path / "missing.stl")
    bad = tmp_path / "bad.stl"
    bad.write_bytes(b"\x00\x01garbage" * 3)
    with pytest.raises(TrocarposeError, match="bad.stl"):
        load_cad(bad)
    empty = tmp_path / "empty.obj"
    empty.write_text("# nothing\nv 0 0 0\nv 1 0 0\n")
    with pytest.raises(TrocarposeError, match="empty.obj"):
        load_cad(empty)
    other = tmp_path / "model.step"
    other.write_text("ISO-10303-21;")
    with pytest.raises(TrocarposeError, match="unsupported"):
        load_cad(other)
    good = tmp_path / "ok.stl"
    trimesh.creation.box().export(good)
    with pytest.raises(TrocarposeError, match="scale"):
        load_cad(good, scale=0.0)


def _parse_ascii_ply(path):
    """Minimal independent reader of the ASCII PLY we write (x y z nx ny nz + triangle faces)."""
    lines = path.read_text().splitlines()
    end = lines.index("end_header")
    header = lines[:end]
    nv = int(next(h for h in header if h.startswith("element vertex")).split()[-1])
    nf = int(next(h for h in header if h.startswith("element face")).split()[-1])
    props = [h.split()[-1] for h in header if h.startswith("property float")]
    body = lines[end + 1 :]
    v = np.array([[float(x) for x in ln.split()] for ln in body[:nv]])
    f = np.array([[int(x) for x in ln.split()] for ln in body[nv : nv + nf]])
    return header, props, v, f


def test_bop_model_round_trip(tmp_path, trocar):
    models = tmp_path / "models"
    ply = write_bop_models(models, trocar, obj_id=1)
    assert ply == models / "obj_000001.ply"
    header, props, v, f = _parse_ascii_ply(ply)
    assert header[:2] == ["ply", "format ascii 1.0"]
    assert props == ["x", "y", "z", "nx", "ny", "nz"]
    np.testing.assert_allclose(v[:, :3], trocar.vertices, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(v[:, 3:], axis=1), 1.0, atol=1e-5)
    assert (f[:, 0] == 3).all()
    np.testing.assert_array_equal(f[:, 1:], trocar.faces)

    back = read_bop_model(ply)
    np.testing.assert_allclose(back.vertices, trocar.vertices, atol=1e-6)
    np.testing.assert_array_equal(back.faces, trocar.faces)

    info = json.loads((models / "models_info.json").read_text())
    e = info["1"]
    assert e["diameter"] == pytest.approx(pdist(trocar.vertices).max(), rel=1e-9)
    lo, hi = trocar.bounds
    for i, ax in enumerate("xyz"):
        assert e[f"min_{ax}"] == pytest.approx(lo[i])
        assert e[f"size_{ax}"] == pytest.approx(hi[i] - lo[i])
    assert e["symmetries_continuous"] == [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]

    # A second object keeps the first; asymmetric objects have no symmetry entry.
    write_bop_models(models, make_instrument_mesh(), obj_id=2, symmetric=False)
    info2 = read_models_info(models / "models_info.json")
    assert sorted(info2) == [1, 2] and info2[1] == e
    assert "symmetries_continuous" not in info2[2]
    # Deterministic bytes.
    first = ply.read_bytes()
    write_bop_models(models, trocar, obj_id=1)
    assert ply.read_bytes() == first


def test_read_bop_model_errors(tmp_path):
    with pytest.raises(TrocarposeError, match="not found"):
        read_bop_model(tmp_path / "obj_000009.ply")
    bad = tmp_path / "obj_000001.ply"
    bad.write_text("ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
    with pytest.raises(TrocarposeError, match="obj_000001.ply"):
        read_bop_model(bad)


def test_symmetry_about_z_is_measured_not_assumed():
    """models_info's continuous symmetry is written only for a model that has it."""

    from trocarpose.trocar.cad import is_symmetric_about_z

    assert is_symmetric_about_z(make_trocar_mesh())
    assert is_symmetric_about_z(trimesh.creation.cylinder(1.2, 2.0, sections=32))
    assert not is_symmetric_about_z(trimesh.creation.box((6.0, 3.0, 2.0)))
    assert not is_symmetric_about_z(trimesh.creation.box((3.0, 3.0, 2.0)))  # 90° symmetric only
    off = trimesh.creation.cylinder(1.2, 2.0, sections=32)
    off.apply_translation([0.5, 0.0, 0.0])  # round, but about another axis
    assert not is_symmetric_about_z(off)


def test_discrete_symmetries_are_measured_from_the_mesh_and_written_as_bop_does(tmp_path):
    """symmetries_discrete for a CAD model that has them: the n-fold turns about z and the half
    turns that put it upside down; the 23G hub (flange on one end) has neither."""
    import json

    from scipy.spatial.transform import Rotation

    from trocarpose.geometry.symmetry import symmetry_from_info
    from trocarpose.trocar.cad import is_symmetric_about_z, models_info_entry, symmetry_of_mesh, write_bop_models

    hub = symmetry_of_mesh(make_trocar_mesh())
    assert hub.continuous_z and not hub.discrete
    assert models_info_entry(make_trocar_mesh(), hub) == models_info_entry(make_trocar_mesh(), True)
    tube = trimesh.creation.cylinder(1.2, 2.0, sections=32)
    tube.apply_translation([0.0, 0.0, 1.0])  # its base at the origin, as a port's CAD is
    s = symmetry_of_mesh(tube)
    assert s.continuous_z and len(s.rotations) == 2
    np.testing.assert_allclose(s.offsets[1], [0.0, 0.0, 2.0], atol=1e-9)  # turned over about z = 1
    np.testing.assert_allclose(s.rotations[1][:, 2], [0.0, 0.0, -1.0], atol=1e-12)
    box = symmetry_of_mesh(trimesh.creation.box((6.0, 3.0, 2.0)))
    assert not box.continuous_z and len(box.rotations) == 4  # D2: half turns about x, y and z
    hexagon = symmetry_of_mesh(trimesh.creation.cylinder(1.0, 3.0, sections=6))
    angles = sorted(round(float(np.degrees(Rotation.from_matrix(R).magnitude()))) for R in hexagon.rotations)
    assert angles == [0, 60, 60, 120, 120] + [180] * 7  # D6 (12), not 7-fold
    # turned about z in its file, its half turns lie between the axes: found all the same
    turned = trimesh.creation.box((3.0, 2.0, 1.5))
    turned.apply_transform(trimesh.transformations.rotation_matrix(np.radians(30), [0, 0, 1]))
    assert len(symmetry_of_mesh(turned).rotations) == 4
    # a tall hexagonal prism is not round (its width, not its height, sets the tolerance), and a
    # tall round tube (a cannula) is round, however its length thins the samples
    tall = trimesh.creation.cylinder(1.2, 8.0, sections=6)
    assert not is_symmetric_about_z(tall) and len(symmetry_of_mesh(tall).rotations) == 12
    cannula = trimesh.creation.annulus(0.6, 1.2, 20.0, sections=128)
    assert is_symmetric_about_z(cannula)
    write_bop_models(tmp_path, trimesh.creation.box((6.0, 3.0, 2.0)), obj_id=2, symmetric=box)
    info = json.loads((tmp_path / "models_info.json").read_text())["2"]
    assert "symmetries_continuous" not in info and len(info["symmetries_discrete"]) == 3
    assert all(len(e) == 16 for e in info["symmetries_discrete"])
    back = symmetry_from_info(info)
    np.testing.assert_allclose(back.rotations, box.rotations, atol=1e-8)


def test_a_round_model_in_the_wrong_frame_is_named_as_round():
    """A hub exported lying down (y up), off the origin or tilted is round about another line: the
    note names that line, rather than leaving "not symmetric: train so3" as the only advice."""
    from trocarpose.trocar.cad import is_symmetric_about_z, not_round_note, round_elsewhere

    hub = make_trocar_mesh(TROCAR_23G)
    cases = {"lying": trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]),
             "off the origin": trimesh.transformations.translation_matrix([3.0, 1.0, 0.0]),
             "tilted": trimesh.transformations.rotation_matrix(0.5, [1, 1, 0])}
    for what, T in cases.items():
        m = hub.copy()
        m.apply_transform(T)
        assert not is_symmetric_about_z(m), what
        point, d = round_elsewhere(m)
        true_d = T[:3, :3] @ [0, 0, 1]
        assert abs(float(d @ true_d)) > 0.9999, (what, d, true_d)
        # the point lies on the true axis (the image of the hub's z line)
        off = (point - T[:3, 3]) - ((point - T[:3, 3]) @ true_d) * true_d
        assert np.linalg.norm(off) < 1e-3, (what, point)
    m = hub.copy()
    m.apply_transform(cases["lying"])
    note = not_round_note(m)
    assert "round about the line through (0, -0.897, 0) mm along (0, 1, 0)" in note and "z axis" in note
    assert round_elsewhere(trimesh.creation.box([1.0, 2.0, 3.0])) is None and not_round_note(trimesh.creation.box([1.0, 2.0, 3.0])) == ""
