"""Object symmetries from models_info.json and the errors that respect them, against brute force
over scipy's rotations."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from trocarpose.errors import TrocarposeError
from trocarpose.geometry.symmetry import (NONE, axis_equivalents, equivalent_poses, make_symmetry, nearest_equivalent,
                                          nearest_truth, symmetric_axis_error_deg, symmetric_rotation_error_deg,
                                          symmetry_from_info)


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
    ({"symmetries_discrete": [_flat(np.eye(3), (np.nan, 0, 0))]}, "not a rotation"),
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
        near = int(np.argmin([Rotation.from_matrix(Rt.T @ Re @ S).magnitude() for S in sym.rotations]))
        np.testing.assert_allclose(nearest_equivalent(Rt, Re, sym), Re @ sym.rotations[near])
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
    np.testing.assert_allclose(axis_equivalents(sym), [[0, 0, 1], [0, 0, -1]])
    assert len(axis_equivalents(make_symmetry([RZ90]))) == 1
    R = Rotation.from_euler("xyz", [20, 30, 40], degrees=True).as_matrix()
    assert symmetric_axis_error_deg(R, -R[:, 2], sym)[0] == pytest.approx(0.0, abs=1e-6)
    Rg, tg = nearest_truth(R, np.ones(3), NONE, axis=-R[:, 2])
    np.testing.assert_array_equal(Rg, R)
    np.testing.assert_array_equal(tg, np.ones(3))
