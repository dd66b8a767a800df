"""Object symmetries from models_info.json and the errors that respect them, against brute force
over scipy's rotations."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from trocarpose.errors import TrocarposeError
from trocarpose.geometry.symmetry import (NONE, anchor_point, axis_only_ignored, equivalent_poses, make_symmetry,
                                          nearest_reading, nearest_truth, readings,
                                          symmetric_axis_error_deg, symmetric_rotation_error_deg, symmetry_from_info)


def _flat(R, t=(0, 0, 0)):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T.reshape(16).tolist()


RZ90 = Rotation.from_euler("z", 90, degrees=True).as_matrix()
FLIP_X = np.diag([1.0, -1.0, -1.0])


def test_bop_entries_are_read_with_the_identity_first_and_no_repeats():
    # a T-LESS-like 4-fold symmetry about z, listed as BOP does (rounded), with the identity once more
    info = {"diameter": 10.0, "symmetries_discrete": [_flat(np.round(RZ90, 6)), _flat(RZ90 @ RZ90), _flat(np.eye(3)),
                                                      _flat(RZ90.T)]}
    s = symmetry_from_info(info)
    assert len(s.rotations) == 4 and s.discrete and not s.continuous_z
    np.testing.assert_allclose(s.rotations[0], np.eye(3))
    for R in s.rotations:
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    back = symmetry_from_info(s.to_json())
    np.testing.assert_allclose(back.rotations, s.rotations, atol=1e-8)
    trocar = symmetry_from_info({"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]})
    assert trocar.continuous_z and not trocar.discrete
    assert symmetry_from_info(None) is NONE and not symmetry_from_info({"diameter": 3.0}).discrete
    # an offset along the axis is the same line
    assert symmetry_from_info({"symmetries_continuous": [{"axis": [0, 0, -2], "offset": [0, 0, 5]}]}).continuous_z


@pytest.mark.parametrize("info, words", [
    ({"symmetries_discrete": [[1, 0, 0]]}, "must be 16 numbers"),
    ({"symmetries_discrete": [_flat(np.diag([1.0, 1.0, -1.0]))]}, "not a rotation"),  # a mirror
    ({"symmetries_discrete": [_flat(2 * np.eye(3))]}, "not a rotation"),
    ({"symmetries_discrete": [_flat(np.eye(3), (np.nan, 0, 0))]}, "not a finite number"),
    ({"symmetries_continuous": [{"axis": [1, 0, 0], "offset": [0, 0, 0]}]}, "only one about the model z axis"),
    ({"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [1, 0, 0]}]}, "only one about the model z axis"),
    ({"symmetries_continuous": [{"offset": [0, 0, 0]}]}, "must be"),
    ({"symmetries_discrete": {"a": 1}}, "must be lists"),
])
def test_bad_entries_are_named(info, words):
    with pytest.raises(TrocarposeError, match=words) as e:
        symmetry_from_info(info, "models/models_info.json: object 3")
    assert str(e.value).startswith("models/models_info.json: object 3: ")


def test_errors_take_the_nearest_equivalent_pose_like_brute_force():
    rng = np.random.default_rng(4)
    sym = make_symmetry([RZ90, RZ90 @ RZ90, RZ90.T, FLIP_X], [(0, 0, 0)] * 3 + [(0, 0, 2.5)])
    for _ in range(50):
        Rt = Rotation.random(random_state=rng).as_matrix()
        k = int(rng.integers(len(sym.rotations)))
        noise = Rotation.from_rotvec(rng.normal(size=3) * 0.05).as_matrix()
        Re = Rt @ sym.rotations[k] @ noise
        brute = [Rotation.from_matrix((Rt @ S).T @ Re).magnitude() for S in sym.rotations]
        e, j = symmetric_rotation_error_deg(Rt, Re, sym)
        assert e == pytest.approx(np.degrees(min(brute)), abs=1e-7) and j == int(np.argmin(brute)) == k
        a = Re[:, 2]
        cands = [np.degrees(np.arccos(np.clip((Rt @ S)[:, 2] @ a, -1, 1))) for S in sym.rotations]
        assert symmetric_axis_error_deg(Rt, a, sym)[0] == pytest.approx(min(cands), abs=1e-6)
        t = rng.normal(size=3) * 50
        Rs, ts = equivalent_poses(Rt, t, sym)
        np.testing.assert_allclose(ts[4], t + Rt @ np.array([0, 0, 2.5]))
        Rg, tg = nearest_truth(Rt, t, sym, rotation=Re)
        np.testing.assert_allclose(Rg, Rs[k])
        np.testing.assert_allclose(tg, ts[k])


def test_a_spool_with_equal_ends_has_two_axes_and_no_symmetry_changes_nothing():
    sym = make_symmetry([FLIP_X], continuous_z=True)
    np.testing.assert_allclose(readings(sym, "s2")[:, :, 2], [[0, 0, 1], [0, 0, -1]])
    assert len(readings(make_symmetry([RZ90]), "s2")) == 1 and len(readings(make_symmetry([RZ90]), "so3")) == 4
    # a cube's quarter turn about x takes z to y: an axis alone cannot use it (said), so3 can
    cube = make_symmetry([Rotation.from_euler("x", 90, degrees=True).as_matrix()])
    assert axis_only_ignored(cube) == 2 and len(readings(cube, "s2")) == 2 and len(readings(cube, "so3")) == 4
    R = Rotation.from_euler("xyz", [20, 30, 40], degrees=True).as_matrix()
    assert symmetric_axis_error_deg(R, -R[:, 2], sym)[0] == pytest.approx(0.0, abs=1e-6)
    Rg, tg = nearest_truth(R, np.ones(3), NONE, axis=-R[:, 2])
    np.testing.assert_array_equal(Rg, R)
    np.testing.assert_array_equal(tg, np.ones(3))


def test_a_listed_generator_closes_into_its_group_and_what_no_object_has_is_refused():
    four = symmetry_from_info({"symmetries_discrete": [_flat(RZ90)]})  # only the generator listed
    assert len(four.rotations) == 4
    full = symmetry_from_info({"symmetries_discrete": [_flat(RZ90), _flat(RZ90 @ RZ90), _flat(RZ90.T)]})
    from trocarpose.geometry.symmetry import same_symmetry

    assert same_symmetry(four, full)
    d6 = make_symmetry([Rotation.from_euler("z", 60, degrees=True).as_matrix(), FLIP_X], [(0, 0, 0), (0, 0, 3.0)])
    assert len(d6.rotations) == 12  # the dihedral group of a hexagonal prism turned over about z = 1.5
    np.testing.assert_allclose(anchor_point(d6), [0.0, 0.0, 1.5], atol=1e-9)
    assert np.all(anchor_point(make_symmetry([RZ90])) == 0)
    for info, words in [({"symmetries_discrete": [_flat(np.eye(3), (3.0, 0, 0))]}, "without turning it"),
                        ({"symmetries_discrete": [_flat(RZ90)[:12] + [5, 5, 5, 7]]}, "last row must be 0 0 0 1"),
                        ({"symmetries_discrete": [_flat(FLIP_X, (0, 0, np.inf))]}, "not a finite number")]:
        with pytest.raises(TrocarposeError, match=words):
            symmetry_from_info(info)
    # a turn that never comes back, or half turns about two lines that do not meet (a translation):
    # no finite group; kept as listed, as BOP's toolkit does, and said
    odd = make_symmetry([Rotation.from_rotvec([0, 0, 1.0]).as_matrix()])
    assert not odd.closed and len(odd.rotations) == 2
    assert not make_symmetry([FLIP_X, np.diag([-1.0, 1.0, -1.0])], [(0, 0, 0), (0, 0, 2.0)]).closed


def test_bop_s_own_measured_symmetries_are_read(caplog):
    """LM's eggbox and glue (models_info.json of the BOP release): fitted, not exact.  The
    eggbox's half turn twice moves 0.15 mm (a group within tolerance); the glue's 178.5° turn
    composes into no finite set and is used as listed, with a note."""
    egg = [-0.999964, -0.00333777, -0.0077452, 0.232611, 0.00321462, -0.999869, 0.0158593, 0.694388,
           -0.00779712, 0.0158338, 0.999844, -0.0792063, 0, 0, 0, 1]
    glue = [-0.999633, 0.026679, 0.00479336, -0.262139, -0.0266744, -0.999644, 0.00100504, -0.197966,
            0.00481847, 0.000876815, 0.999988, 0.0321652, 0, 0, 0, 1]
    s = symmetry_from_info({"diameter": 164.63, "symmetries_discrete": [egg]}, "lm/models_info.json: object 8")
    assert s.closed and len(s.rotations) == 2
    p = anchor_point(s)  # a slight screw (0.075 mm along its axis): a point kept to that accuracy
    assert np.abs((s.rotations[1] - np.eye(3)) @ p + s.offsets[1]).max() < 0.1
    caplog.clear()
    again = symmetry_from_info(s.to_json(), "run/config.json: symmetry")  # a run reads back its own
    assert again.closed and len(again.rotations) == 2 and not caplog.text
    s = symmetry_from_info({"diameter": 175.89, "symmetries_discrete": [glue]}, "lm/models_info.json: object 11")
    assert not s.closed and len(s.rotations) == 2
    assert "lm/models_info.json: object 11: the listed symmetries_discrete do not compose" in caplog.text
    # a 24-fold part turned over, its matrices rounded to 4 decimals: closed, 48 poses, no drift
    rz = Rotation.from_euler("z", [[15.0]], degrees=True).as_matrix()[0]
    s = make_symmetry([np.round(rz, 4), FLIP_X], [(0, 0, 0), (0, 0, 3.0)])
    assert s.closed and len(s.rotations) == 48
    turns = sorted(np.degrees(Rotation.from_matrix(s.rotations[s.rotations[:, 2, 2] > 0]).magnitude()))
    np.testing.assert_allclose(np.unique(np.round(turns, 1)), np.arange(0, 181, 15), atol=0.1)


def test_a_round_object_is_read_by_its_axis_not_by_its_roll():
    """With a continuous symmetry about z the roll means nothing: the nearest equivalent is chosen
    by the axis, for scoring and for a track (a whole-rotation choice picked the flipped pose for
    a 17.5° axis error at a roll far off)."""
    sym = make_symmetry([FLIP_X], [(0.0, 0.0, 2.0)], continuous_z=True)
    Rt = Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_matrix()
    tilt = Rotation.from_rotvec(np.radians(17.5) * np.array([1.0, 0, 0])).as_matrix()
    Re = Rt @ tilt @ Rotation.from_euler("z", 170, degrees=True).as_matrix()  # roll far off
    Rg, tg = nearest_truth(Rt, np.zeros(3), sym, rotation=Re)
    np.testing.assert_allclose(Rg, Rt)  # the listed pose: its axis is 17.5° away, the flipped one's 162.5°
    a, p, R = nearest_reading(sym, Re[:, 2], np.zeros(3), Re, ref_axis=Rt[:, 2], ref_rotation=Rt)
    np.testing.assert_array_equal(a, Re[:, 2])
    a, p, R = nearest_reading(sym, -Re[:, 2], np.zeros(3), Re @ FLIP_X, ref_axis=Rt[:, 2], ref_rotation=Rt)
    np.testing.assert_allclose(a, Re[:, 2], atol=1e-12)
    np.testing.assert_allclose(p, Re @ FLIP_X @ [0, 0, 2.0], atol=1e-12)  # the origin of the other reading
