"""Test-time augmentation: each crop transform must be exactly the image of a mirrored/transposed
world, checked against the real crop, positional-encoding, translation and allocentric code."""

import numpy as np
import pytest

from trocarpose.camera import Camera
from trocarpose.geometry import angle_between_deg
from trocarpose.pose.allocentric import ego_to_allo_axis
from trocarpose.pose.codebook import CodebookMatcher, build_codebook, neighbor_table
from trocarpose.pose.crop import CropBox, positional_encoding, ray_direction
from trocarpose.pose.translation import encode_translation
from trocarpose.pose.tta import (MODES, act_on_axes, augment_batch, combine_similarities, entry_maps,
                                 unact_on_axes, unmap_axes, unmap_deltas, unmap_masks, variants)

# A square camera with the principal point at the centre and fx = fy: mirroring x or y about the
# principal point and swapping x and y map it to itself.
CAM = Camera(K=np.array([[1050.0, 0, 480.0], [0, 1050.0, 480.0], [0, 0, 1]]), width=960, height=960)
RNG = np.random.default_rng(11)


def _world(v, p):
    """The world transform of a variant on camera-frame points/vectors (...,3)."""
    return act_on_axes(p, v)


def _pixel(v, uv):
    """The same transform on pixels about the principal point (cx = cy = 480)."""
    q = np.array(uv, float) - 480.0
    q = act_on_axes(np.append(q, 0.0), v)[:2]
    return q + 480.0


def test_d4_is_a_group_of_eight_distinct_axis_maps_with_inverses():
    a = np.array([0.3, -0.5, -0.81])
    a /= np.linalg.norm(a)
    images = {tuple(np.round(act_on_axes(a, v), 9)) for v in MODES["d4"]}
    assert len(images) == 8
    for v in MODES["d4"]:
        np.testing.assert_allclose(unact_on_axes(act_on_axes(a, v), v), a, atol=1e-12)
    assert variants("none") == [(False, False, False)]
    with pytest.raises(ValueError, match="unknown test-time augmentation"):
        variants("rot90")


@pytest.mark.parametrize("v", MODES["d4"])
def test_augmented_positional_encoding_is_that_of_the_transformed_crop(v):
    box = CropBox(301.7, 655.2, 41.0, 24)
    pe = positional_encoding(CAM, box)
    x = np.zeros((1, 5, 24, 24), np.float32)
    x[0, 3:] = pe
    got = augment_batch(x, [v])[0, 3:]
    cu, cv = _pixel(v, [box.cu, box.cv])
    want = positional_encoding(CAM, CropBox(cu, cv, box.side, box.size))
    np.testing.assert_allclose(got, want, atol=1e-6)


@pytest.mark.parametrize("v", MODES["d4"])
def test_unmapped_delta_and_axis_are_those_of_the_transformed_world(v):
    box = CropBox(610.0, 388.0, 50.0, 48)
    t = np.array([4.0, -2.5, 130.0])
    d = encode_translation(t, CAM, box)
    cu, cv = _pixel(v, [box.cu, box.cv])
    d_v = encode_translation(_world(v, t), CAM, CropBox(cu, cv, box.side, box.size))
    np.testing.assert_allclose(unmap_deltas(d_v[None], [v]), d, atol=1e-9)
    # allocentric axes transform like camera-frame vectors: g(allo(a, ray)) = allo(g a, g ray)
    a = np.array([0.2, 0.4, -0.9])
    a /= np.linalg.norm(a)
    ray = ray_direction(CAM, np.array([box.cu, box.cv]))
    ray_v = ray_direction(CAM, np.array([cu, cv]))
    np.testing.assert_allclose(ego_to_allo_axis(_world(v, a), ray_v), act_on_axes(ego_to_allo_axis(a, ray), v),
                               atol=1e-9)
    np.testing.assert_allclose(unmap_axes(act_on_axes(a, v)[None] * 3.0, [v]), a, atol=1e-12)


def test_masks_round_trip_through_augmentation():
    x = RNG.normal(size=(3, 5, 16, 16)).astype(np.float32)
    vs = MODES["d4"]
    aug = augment_batch(x, vs)  # variant-major (8*3, 5, 16, 16)
    for i in range(3):
        per_variant = aug[i::3][:, :2]
        for k, v in enumerate(vs):
            np.testing.assert_array_equal(unmap_masks(per_variant[k:k + 1], [v]), x[i, :2])
        np.testing.assert_allclose(unmap_masks(per_variant, vs), x[i, :2], atol=1e-6)


def test_combined_similarities_peak_at_the_true_axis():
    entries = build_codebook("s2", 2000, 90.0, [0, 0, -1.0])
    m = CodebookMatcher("s2", entries, RNG.normal(size=(2000, 8)), neighbor_table("s2", entries, 8))
    vs = MODES["flip4"]
    maps = entry_maps(m.axes, m.knn, vs)
    a0 = np.array([0.35, -0.2, -0.91])
    a0 /= np.linalg.norm(a0)
    # what a perfect network would score in each view: closeness to the transformed axis, with
    # a wrong second mode (the mirrored tilt) in the identity view
    sims = []
    for k, v in enumerate(vs):
        s = m.axes @ act_on_axes(a0, v)
        if k == 0:
            s = np.maximum(s, 1.02 * (m.axes @ np.array([-a0[0], -a0[1], a0[2]])))
        sims.append(s)
    single = m.match_similarities(sims[0])
    combined = m.match_similarities(combine_similarities(sims, maps))
    assert angle_between_deg(single.orientation, a0) > 20.0
    assert angle_between_deg(combined.orientation, a0) < 1.5
    with pytest.raises(ValueError, match="similarities"):
        m.match_similarities(np.zeros(10))


def test_unknown_tta_is_a_clear_error():
    from trocarpose.errors import TrocarposeError
    from trocarpose.pose import PoseEstimator

    with pytest.raises(TrocarposeError, match="unknown test-time augmentation 'rot90'"):
        PoseEstimator.from_dir(None, tta="rot90")
