"""SORT on synthetic box tracks: crossing, occlusion gap, re-entry after death, birth after min_hits."""

import numpy as np
import pytest

from trocarpose.errors import TrocarposeError
from trocarpose.track.sort import Sort, center_distance_matrix, iou_matrix


def box(cx, cy, s=20.0):
    return [cx - s / 2, cy - s / 2, s, s]


def run(sort, frames):
    """frames: list of lists of boxes -> list of {track_id: (status, det_index)} per frame."""
    out = []
    for boxes in frames:
        rep = sort.step(np.array(boxes, dtype=float).reshape(-1, 4))
        out.append({t.track_id: (t.status, t.det_index) for t in rep})
    return out


def test_iou_and_center_distance_against_hand_values():
    a = np.array([[0, 0, 10, 10]], float)
    b = np.array([[5, 0, 10, 10], [20, 20, 10, 10]], float)
    np.testing.assert_allclose(iou_matrix(a, b), [[50 / 150, 0.0]])
    np.testing.assert_allclose(center_distance_matrix(a, b), [[0.5, np.hypot(20, 20) / 10]])


def test_two_objects_crossing_keep_their_ids():
    rng = np.random.default_rng(0)
    frames = []
    for k in range(40):
        a = box(100 + 8 * k, 200 + 0.5 * k)  # left -> right
        b = box(420 - 8 * k, 206 - 0.5 * k)  # right -> left, crosses A at k = 20
        boxes = [np.add(a, rng.normal(0, 0.5, 4) * [1, 1, 0, 0]), np.add(b, rng.normal(0, 0.5, 4) * [1, 1, 0, 0])]
        frames.append(boxes[:: 1 if k % 2 else -1])  # detector order is arbitrary
    out = run(Sort(), frames)

    def obj_of(k, tid):  # which object (0 = A, 1 = B) the track got at frame k
        return out[k][tid][1] if k % 2 else 1 - out[k][tid][1]

    first = obj_of(0, 1)
    for k, rep in enumerate(out):
        assert set(rep) == {1, 2}
        assert obj_of(k, 1) == first and obj_of(k, 2) == 1 - first, f"id switch at frame {k}"


def test_occlusion_shorter_than_max_age_keeps_id_and_reports_predicted():
    sort = Sort(max_age=8)
    frames = [[box(100 + 5 * k, 100)] if not (10 <= k < 16) else [] for k in range(30)]
    out = run(sort, frames)
    assert all(set(r) == {1} for r in out)
    assert [out[k][1][0] for k in range(10, 16)] == ["predicted"] * 6
    assert out[16][1][0] == "tracked" and out[16][1][1] == 0


def test_reentry_after_death_reclaims_id_and_far_newcomer_gets_a_new_one():
    sort = Sort(max_age=5, min_hits=3, memory_frames=100)
    frames = [[box(300, 300)] for _ in range(10)] + [[] for _ in range(30)] + [[box(306, 296)] for _ in range(10)]
    out = run(sort, frames)
    assert out[9] == {1: ("tracked", 0)}
    assert out[20] == {}  # dead (beyond max_age), not reported
    assert 1 not in out[41]  # the returning one is tentative again for min_hits frames
    assert out[42] == {1: ("tracked", 0)}  # ... then reclaims id 1 (not 'new': the consumer knows it)
    # an object elsewhere is a new trocar
    out2 = run(sort, [[box(306, 296), box(900, 500)] for _ in range(4)])
    assert out2[-1][1][0] == "tracked" and out2[-1][2][0] == "tracked" and out2[2][2][0] == "new"


def test_a_trocar_shrunk_by_an_instrument_before_it_vanished_reclaims_its_id_whole():
    """Its last boxes were the visible part (15 px of a 26 px hub); it comes back whole (31 px,
    the camera moved closer): 2x its last box, but like the boxes it had before."""
    sort = Sort(max_age=5, min_hits=3, memory_frames=100)
    frames = ([[box(300, 300, 26)] for _ in range(20)] + [[box(300, 300, s)] for s in (22, 18, 15)]
              + [[] for _ in range(20)] + [[box(302, 301, 31)] for _ in range(6)])
    out = run(sort, frames)
    assert out[-1] == {1: ("tracked", 0)}


def test_an_id_reclaimed_again_and_again_keeps_one_level_of_its_past():
    """Each re-identification hands the new track its dead predecessor's own state: after 20
    returns the payload holds one "memory" level, not a chain of 20."""
    sort = Sort(max_age=3, min_hits=2, memory_frames=100)
    frames = []
    for _ in range(20):
        frames += [[box(300, 300)] for _ in range(6)] + [[] for _ in range(6)]
    for k, dets in enumerate(frames):
        sort.update(np.array(dets, float).reshape(-1, 4), np.ones(len(dets)))
        for t in sort.tracks:
            t.payload.setdefault("born", k)  # the tracker's own state, as it keeps it
    t = next(t for t in sort.tracks + [m for m in sort.memory] if t.track_id == 1)
    assert [u.track_id for u in sort.tracks if u.confirmed] in ([], [1]) and sort._next_id == 2
    past = t.payload.get("memory")
    assert past is not None and "memory" not in past and past["born"] < t.payload["born"]


def test_memory_expires():
    sort = Sort(max_age=2, min_hits=2, memory_frames=10)
    run(sort, [[box(50, 50)]] * 4 + [[]] * 20)
    out = run(sort, [[box(50, 50)]] * 3)
    assert out[-1] == {2: ("tracked", 0)}


def test_birth_after_min_hits_and_false_positives_burn_no_ids():
    sort = Sort(min_hits=3)
    frames = [[] for _ in range(5)]
    frames += [[box(500, 400)]]  # a one-frame false positive
    frames += [[] for _ in range(3)]
    frames += [[box(200, 200)] for _ in range(5)]
    out = run(sort, frames)
    assert all(r == {} for r in out[:11])
    assert out[11] == {1: ("new", 0)}  # third consecutive hit, and the id is 1, not 2
    assert out[12] == {1: ("tracked", 0)}


def test_first_frames_report_at_once_like_reference_sort():
    out = run(Sort(min_hits=3), [[box(100, 100), box(300, 100)]] * 2)
    assert out[0] == {1: ("new", 0), 2: ("new", 1)}
    assert out[1] == {1: ("tracked", 0), 2: ("tracked", 1)}


def test_three_trocars_under_fast_camera_motion_center_metric_beats_iou():
    """Boxes of 20 px moving 30 px/frame never overlap between frames: IoU loses them, centres do not."""
    rng = np.random.default_rng(1)
    base = np.array([[300.0, 300.0], [380.0, 320.0], [340.0, 400.0]])
    frames = []
    for k in range(60):
        shift = np.array([191.0 * np.sin(2 * np.pi * k / 40), 10 * np.sin(k / 5)])  # peak 30 px/frame
        frames.append([box(*(c + shift + rng.normal(0, 0.7, 2))) for c in base])
    out = run(Sort(metric="center"), frames)
    assert all(set(r) == {1, 2, 3} for r in out)
    assert all(all(r[i][1] == i - 1 for i in (1, 2, 3)) for r in out)
    # the reference IoU cost cannot even pair a 20 px box with itself 30 px further on
    for metric, ok in (("iou", False), ("center", True)):
        sort = Sort(metric=metric)
        sort.step(np.array([box(100, 100)]))
        sort.predict()
        assert (sort.cost_matrix(np.array([box(130, 100)]))[0, 0] < 1e6) == ok


def test_abrupt_camera_reversal_keeps_ids():
    """The camera stops dead and goes back: the prediction overshoots, the second stage recovers."""
    base = np.array([[300.0, 300.0], [400.0, 320.0]])
    frames = [[box(*(c + [25.0 * (k if k < 20 else 40 - k), 0])) for c in base] for k in range(40)]
    out = run(Sort(), frames)
    assert all(set(r) == {1, 2} for r in out)  # no new ids, both reported throughout
    assert all(r[1][1] in (0, None) and r[2][1] in (1, None) for r in out)  # never swapped
    coasting = [k for k, r in enumerate(out) if r[1][0] == "predicted"]
    assert len(coasting) <= 2 and all(20 <= k <= 23 for k in coasting)


def test_invalid_params_and_detections():
    with pytest.raises(TrocarposeError, match="metric"):
        Sort(metric="mahalanobis")
    with pytest.raises(TrocarposeError, match="max_age"):
        Sort(max_age=-1)
    sort = Sort()
    rep = sort.step(np.array([[np.nan, 0, 10, 10], [0, 0, 0, 10], [10, 10, 20, 20]]))
    assert [t.det_index for t in rep] == [2]


def test_a_moved_view_after_a_gap_gives_new_ids_not_a_neighbours():
    """Three trocars 130 px apart die in a gap while the view moves 80 px (or exactly one
    spacing): back together, the layout tells the move, and each gets its own id.  One that
    comes back alone next to a neighbour's old box (50 px, its own 80 px) is ambiguous: a new id."""
    xs = [300.0, 430.0, 560.0]
    for move in (80.0, 130.0):
        sort = Sort(max_age=3, min_hits=3, memory_frames=100)
        run(sort, [[box(x, 300, 25) for x in xs] for _ in range(6)])
        run(sort, [[] for _ in range(6)])  # all three died (gap longer than max_age)
        out = run(sort, [[box(x + move, 300, 25) for x in xs] for _ in range(4)])
        assert {k: v[1] for k, v in out[-1].items()} == {1: 0, 2: 1, 3: 2}, move
    sort = Sort(max_age=3, min_hits=3, memory_frames=100)
    run(sort, [[box(x, 300, 25) for x in xs] for _ in range(6)])
    run(sort, [[] for _ in range(6)])
    assert set(run(sort, [[box(xs[0] + 80, 300, 25)] for _ in range(4)])[-1]) == {4}
    # two of three back where they were: "no move" and "one spacing" fit the layout equally, so
    # the nearest old boxes decide, as for a single one (a feed gap with a static camera)
    sort = Sort(max_age=3, min_hits=3, memory_frames=100)
    run(sort, [[box(x, 300, 25) for x in xs] for _ in range(6)])
    run(sort, [[] for _ in range(6)])
    assert {k: v[1] for k, v in run(sort, [[box(x, 300, 25) for x in xs[1:]] for _ in range(4)])[-1].items()} == {2: 0, 3: 1}
    sort = Sort(max_age=3, min_hits=3, memory_frames=100)
    run(sort, [[box(x, 300, 25) for x in xs] for _ in range(6)])
    run(sort, [[] for _ in range(6)])
    out = run(sort, [[box(x + 6, 300, 25) for x in xs] for _ in range(4)])
    assert set(out[-1]) == {1, 2, 3} and all(out[-1][i][1] == i - 1 for i in (1, 2, 3))


def test_a_coasting_track_does_not_take_a_box_of_another_size_or_a_neighbours_ghost():
    sort = Sort(max_age=20, min_hits=2)
    run(sort, [[box(200, 200, 25), box(330, 200, 25)] for _ in range(5)])
    run(sort, [[box(330, 200, 25)] for _ in range(3)])  # trocar 1 hidden: coasting
    # a 55-px blob where trocar 1 was, and a ghost right beside trocar 2
    out = run(sort, [[box(330, 200, 25), box(205, 205, 55), box(300, 200, 24)]])
    assert out[0][1][0] == "predicted" and out[0][2] == ("tracked", 0)
    out = run(sort, [[box(330, 200, 25), box(204, 201, 25)]])  # the trocar itself is back
    assert out[0][1] == ("tracked", 1)


def test_weak_detections_continue_a_trocar_but_start_none():
    sort = Sort(max_age=5, min_hits=3)
    run(sort, [[box(200, 200, 25)] for _ in range(4)])
    frames = [[box(201, 200, 25), box(232, 170, 20)] for _ in range(6)]  # a faint blob beside it
    scores = np.array([0.3, 0.25])  # both under 0.4: admitted by the search next to the trocar
    for f in frames:
        sort.predict()
        rep = sort.update(np.array(f, float), scores, min_new_score=0.4)
        assert [(t.track_id, t.status, t.det_index) for t in rep] == [(1, "tracked", 0)]
    assert len(sort.tracks) == 1  # no tentative track for the blob either


def test_a_weak_box_does_not_take_a_track_from_a_strong_one():
    # the weak-detection rule acts inside the assignment: a weak box on a tentative track must not
    # win it from the strong box half a box away (which would then start a second track)
    sort = Sort(min_hits=3, confirm_at_start=False)
    sort.predict()
    sort.update(np.array([box(100, 100)], float), np.array([0.9]), min_new_score=0.4)
    sort.predict()
    sort.update(np.array([box(100, 100), box(110, 100)], float), np.array([0.3, 0.9]), min_new_score=0.4)
    assert len(sort.tracks) == 1 and sort.tracks[0].hits == 2 and sort.tracks[0].det_index == 1


def test_reclaiming_allows_for_how_far_an_old_trocar_may_have_drifted():
    # Two trocars 130 px apart during a slow pan (3 px/frame), both hidden for 35 frames while it
    # goes on: each comes back about 110 px on, the first right next to where its neighbour was
    # last seen.  By the old boxes alone the first took the second's id; by the drift along the
    # last motion it is its own.  Coming back together, their layout tells the move: own ids.
    sort = Sort(max_age=5, min_hits=3, memory_frames=100)
    run(sort, [[box(300 + 3 * k, 300, 25), box(430 + 3 * k, 300, 25)] for k in range(15)])
    run(sort, [[] for _ in range(35)])
    out = run(sort, [[box(300 + 3 * k, 300, 25), box(430 + 3 * k, 300, 25)] for k in range(50, 54)])
    assert {k: v[1] for k, v in out[-1].items()} == {1: 0, 2: 1}
    # the first back alone: by its old box it is the second, by the drift the first; the two
    # disagree, so it gets a new id (the view may as well have stopped)
    sort = Sort(max_age=5, min_hits=3, memory_frames=100)
    run(sort, [[box(300 + 3 * k, 300, 25), box(430 + 3 * k, 300, 25)] for k in range(15)])
    run(sort, [[] for _ in range(35)])
    assert set(run(sort, [[box(300 + 3 * k, 300, 25)] for k in range(50, 54)])[-1]) == {3}
    # The pan went back instead (60 px) and the second trocar returns first, onto the first one's
    # stretch of drift: it is not given the first one's id; the first then gets its own back.
    sort = Sort(max_age=5, min_hits=3, memory_frames=100)
    run(sort, [[box(300 + 3 * k, 300, 25), box(400 + 3 * k, 300, 25)] for k in range(15)])
    run(sort, [[] for _ in range(30)])
    a, b = box(282, 300, 25), box(382, 300, 25)
    assert set(run(sort, [[b]] * 4)[-1]) == {3}
    assert {k: v[1] for k, v in run(sort, [[b, a]] * 4)[-1].items()} == {3: 0, 1: 1}
    # Leaving the image during a fast pan (25 px/frame): a stretch that long would sweep past
    # the neighbours, so it is looked for at its last box, where a pan back brings it.
    sort = Sort(max_age=3, min_hits=3, memory_frames=100)
    run(sort, [[box(900 + 25 * k, 300, 25), box(1030 + 25 * k, 300, 25)] for k in range(8)])
    run(sort, [[] for _ in range(30)])
    out = run(sort, [[box(1080, 300, 25), box(1220, 300, 25)] for _ in range(4)])  # the pan came back
    assert {k: v[1] for k, v in out[-1].items()} == {1: 0, 2: 1}
    # ... and a newcomer one trocar spacing ahead of a hidden one's last box is not it
    sort = Sort(max_age=3, min_hits=3, memory_frames=100)
    run(sort, [[box(300 + 25 * k, 300, 25)] for k in range(8)])
    run(sort, [[] for _ in range(30)])
    assert set(run(sort, [[box(605, 300, 25)] for _ in range(4)])[-1]) == {2}


def test_tracks_lost_together_in_a_camera_jerk_get_their_own_trocars_back():
    # A 2-frame jerk of 50 px throws both filters' velocities to the right; after two missed frames
    # the trocars are back where they were.  The left track's prediction is then nearest to the
    # right trocar's box: the assignment, not "nearest track first", must give each its own (by
    # nearest first, the left id took the right trocar and the left one got a new id).
    sort = Sort(max_age=5, min_hits=3)
    xs = [535.0, 680.0]
    still = [[box(x, 450, 25) for x in xs]]
    moved = [[box(x + 50, 450, 25) for x in xs]]
    run(sort, still * 10 + moved * 2 + [[]] * 2)
    out = run(sort, still * 3)
    assert all({k: v[1] for k, v in o.items()} == {1: 0, 2: 1} for o in out)


def test_a_ghost_beside_a_trocar_that_flickered_out_is_not_a_hidden_ones():
    # A hidden for 6 frames, B missed the last frame only: a ghost next to B (an instrument tip)
    # is nearer to B, lost more recently, so A's widened gate may not reach it
    sort = Sort(max_age=10, min_hits=3)
    run(sort, [[box(300, 300, 25), box(400, 300, 25)]] * 10 + [[box(400, 300, 25)]] * 5 + [[]])
    out = run(sort, [[box(400, 300, 25), box(370, 300, 25)]])
    assert out[-1] == {1: ("predicted", None), 2: ("tracked", 0)}


def test_a_view_that_jumps_and_snaps_back_keeps_each_id_on_its_trocar():
    # One frame of a bumped view (50 px left), then back: the constant-velocity predictions
    # overshoot by as much again, so each trocar's nearest prediction was its neighbour's.  The
    # layout shows the jump, and the tracks follow it.
    for jump in (-50.0, 60.0, -80.0):
        sort = Sort(max_age=5, min_hits=3)
        xs = [535.0, 670.0]
        still = [[box(x, 450, 25) for x in xs]]
        out = run(sort, still * 10 + [[box(x + jump, 450, 25) for x in xs]] + still * 6)
        assert all({k: v[1] for k, v in o.items()} == {1: 0, 2: 1} for o in out[10:]), jump
        assert sort.last_shift is None  # nothing to follow once the view is still again
    # a small common move is the gate's to follow, not a jump
    sort = Sort(max_age=5, min_hits=3)
    run(sort, [[box(x, 450, 25) for x in (535.0, 670.0)]] * 10)
    run(sort, [[box(x + 20, 450, 25) for x in (535.0, 670.0)]])
    assert sort.last_shift is None


def test_a_ghost_one_spacing_away_is_no_view_jump():
    # R hidden; a ghost one trocar spacing left of L: shifting everything by a spacing would fit
    # two boxes (L onto the ghost, R onto L) where no shift fits one, but L is where it was
    # predicted, so the view did not jump and nothing swaps
    sort = Sort(max_age=5, min_hits=3)
    run(sort, [[box(535, 450, 25), box(670, 450, 25)]] * 10)
    out = run(sort, [[box(535, 450, 25), box(400, 450, 25)]])
    assert sort.last_shift is None and out[-1][1] == ("tracked", 0) and out[-1][2][0] == "predicted"


def _seen(cx, cy, s, width):
    """The box a detector gives of a trocar centred at (cx, cy): cut by the image's left and right
    borders, and none once less than half of it is in view."""
    x0, x1 = max(cx - s / 2, 0.0), min(cx + s / 2, width)
    return [x0, cy - s / 2, x1 - x0, s] if x1 - x0 >= s / 2 else None


@pytest.mark.parametrize("far", [690.0, 720.0, 780.0])
def test_a_fast_pan_out_and_back_gives_no_trocar_its_neighbours_id(far):
    # The view pans left at 30 px a frame (more than a 25-px box) until both trocars are out, and
    # straight back.  Each frame of the pan used to look like a view jump, whose restarted velocity
    # never caught up: the left trocar, lost at the border, coasted back into the image, and the
    # right one, coming back first, took its id.  The repeated shift is a pan: the velocity takes it.
    W, step = 1280.0, 30.0
    n = int(far / step)
    shifts = [0.0] * 5 + [-step * k for k in range(1, n + 1)] + [-step * k for k in range(n - 1, -1, -1)] + [0.0] * 10
    xs = {"left": 546.0, "right": 680.0}
    sort = Sort()
    owner: dict[int, set] = {}
    for k, sh in enumerate(shifts):
        seen = {name: _seen(x + sh, 470.0, 25.0, W) for name, x in xs.items()}
        names = [name for name, b in seen.items() if b is not None]
        for t in sort.step(np.array([seen[name] for name in names], float).reshape(-1, 4)):
            if t.det_index is not None:
                owner.setdefault(t.track_id, set()).add(names[t.det_index])
        if k == 5 + n // 2:  # mid-pan, both in view: followed by the velocity, not by a jump every frame
            assert sort.last_shift is None
    assert all(len(v) == 1 for v in owner.values()), owner  # no id measured on both trocars
    assert owner[1] == {"right"} or owner[1] == {"left"}
