"""MapTR's Chamfer AP / mAP: hand-worked values, invariants and input checks."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.distance import cdist

from bevenv.eval.metrics import (
    AP_VARIANTS,
    MAP_AP_CLASSES,
    MapAPAccumulator,
    average_precision,
    chamfer_distance_matrix,
    map_ap_key,
    map_ap_keys,
    map_ap_metrics,
    match_frame,
    resample_polylines,
)
from bevenv.eval.metrics.polyline_buffer import (
    buffer_pieces,
    buffers_meet,
    buffers_meet_matrix,
    convex_pieces_meet,
)
from bevenv.types import MAP_POINTS, MapClass, VectorMap

DIV, BND, PED, CTR = MapClass.DIVIDER, MapClass.BOUNDARY, MapClass.PED_CROSSING, MapClass.CENTERLINE


def segment(x0, y0, x1, y1, n=MAP_POINTS):
    t = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - t) * np.array([x0, y0], float) + t * np.array([x1, y1], float)


def rectangle(x0, y0, x1, y1, n=MAP_POINTS):
    """Closed polygon (first vertex = last) with n vertices, as ped crossings are stored."""
    corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]], float)
    return resample_polylines(corners[None], n)[0]


def vmap(elements, scores=None):
    """VectorMap from [(MapClass, (P, 2) points), ...]."""
    if not elements:
        empty = VectorMap.empty()
        if scores is None:
            return empty
        return VectorMap(empty.points, empty.classes, empty.instance_ids, np.zeros(0))
    return VectorMap(
        points=np.stack([p for _, p in elements]).astype(np.float32),
        classes=np.array([int(c) for c, _ in elements], np.int64),
        instance_ids=np.arange(len(elements), dtype=np.int64),
        scores=None if scores is None else np.asarray(scores, np.float32),
    )


def scene(offset=0.0):
    """A frame with every class: 2 dividers, 2 boundaries, 1 crossing, 1 centerline."""
    return [
        (DIV, segment(-1.75, -30, -1.75, 30) + [offset, 0]),
        (DIV, segment(1.75, -30, 1.75, 30) + [offset, 0]),
        (BND, segment(-5.25, -30, -5.25, 30) + [offset, 0]),
        (BND, segment(5.25, -30, 5.25, 30) + [offset, 0]),
        (PED, rectangle(-5.25, 10, 5.25, 14) + [offset, 0]),
        (CTR, segment(0.0, -30, 0.0, 30) + [offset, 0]),
    ]


def shifted(elements, cls, dx):
    return [(c, p + [dx, 0.0] if c == cls else p) for c, p in elements]


# --- Chamfer distance -------------------------------------------------------------------


def test_chamfer_of_identical_polylines_is_zero():
    rng = np.random.default_rng(0)
    lines = np.cumsum(rng.normal(0, 1, (4, 30, 2)), axis=1)
    d = chamfer_distance_matrix(lines, lines)
    np.testing.assert_array_equal(np.diag(d), 0.0)
    assert (d[~np.eye(4, dtype=bool)] > 0).all()


def test_chamfer_of_parallel_segments_one_metre_apart_is_one():
    # Both resampled to 100 points at the same x: every point's nearest neighbour on the
    # other segment is the one straight across, 1 m away -> (1 + 1) / 2 = 1.0.
    a = resample_polylines(segment(0, 0, 10, 0, 2)[None], 100)
    b = resample_polylines(segment(0, 1, 10, 1, 2)[None], 100)
    np.testing.assert_allclose(chamfer_distance_matrix(a, b), [[1.0]])


def test_chamfer_averages_both_directions():
    # pred {(0,0), (2,0)}, gt {(0,0), (0,0)}: pred->gt = mean(0, 2) = 1, gt->pred = 0,
    # so (1 + 0) / 2 = 0.5 (a max or a one-sided mean would give 2 or 1).
    pred = np.array([[[0.0, 0.0], [2.0, 0.0]]])
    gt = np.zeros((1, 2, 2))
    np.testing.assert_allclose(chamfer_distance_matrix(pred, gt), [[0.5]])


def test_chamfer_is_symmetric_and_matches_brute_force():
    rng = np.random.default_rng(1)
    a = np.cumsum(rng.normal(0, 1, (5, 17, 2)), axis=1)
    b = np.cumsum(rng.normal(0, 1, (3, 23, 2)), axis=1)
    d = chamfer_distance_matrix(a, b)
    assert d.shape == (5, 3)
    np.testing.assert_allclose(chamfer_distance_matrix(b, a), d.T)
    for i in range(5):
        for j in range(3):
            pair = cdist(a[i], b[j])
            np.testing.assert_allclose(d[i, j], (pair.min(1).mean() + pair.min(0).mean()) / 2)


def test_chamfer_max_distance_sets_exactly_the_pairs_beyond_it_to_inf():
    rng = np.random.default_rng(2)
    a = rng.uniform(-30, 30, (20, 1, 2)) + rng.normal(0, 1, (20, 10, 2))
    b = rng.uniform(-30, 30, (15, 1, 2)) + rng.normal(0, 1, (15, 10, 2))
    full = chamfer_distance_matrix(a, b)
    pruned = chamfer_distance_matrix(a, b, max_distance=3.0)
    kept = np.isfinite(pruned)
    assert 0 < kept.sum() < kept.size
    np.testing.assert_array_equal(kept, full <= 3.0)
    np.testing.assert_allclose(pruned[kept], full[kept])
    assert chamfer_distance_matrix(a[:0], b).shape == (0, 15)


# --- resampling -------------------------------------------------------------------------


def test_resample_is_even_by_arc_length_and_keeps_ends():
    # Vertices bunched at one end; a kink makes the path 10 + 10 = 20 m long.
    line = np.array([[[0, 0], [0.1, 0], [0.2, 0], [10, 0], [10, 10]]], float)
    out = resample_polylines(line, 5)
    np.testing.assert_allclose(out[0], [[0, 0], [5, 0], [10, 0], [10, 5], [10, 10]], atol=1e-12)
    assert resample_polylines(line).shape == (1, 100, 2)


def test_resample_handles_repeated_vertices_zero_length_and_polygons():
    repeated = np.array([[[0, 0], [0, 0], [4, 0], [4, 0]]], float)
    np.testing.assert_allclose(resample_polylines(repeated, 3)[0], [[0, 0], [2, 0], [4, 0]])
    point = np.full((1, 6, 2), 3.0)
    np.testing.assert_array_equal(resample_polylines(point, 4), np.full((1, 4, 2), 3.0))
    # Unit square, perimeter 4: 5 samples land on the corners, closed again at the end.
    square = np.array([[[0, 0], [1, 0], [1, 1], [0, 1], [0, 0]]], float)
    np.testing.assert_allclose(resample_polylines(square, 9)[0, ::2], square[0], atol=1e-12)
    assert resample_polylines(np.zeros((0, 20, 2)), 7).shape == (0, 7, 2)


def test_uneven_vertices_are_resampled_before_matching():
    # The same 30 m divider given with 18 of its 20 vertices in the first metre: as raw
    # point sets the Chamfer distance is about 1.9 m, after arc-length resampling it is 0.
    y = np.r_[np.linspace(0, 1, MAP_POINTS - 2), 15, 30]
    bunched = np.stack([np.zeros_like(y), y], axis=1)
    even = segment(0, 0, 0, 30)
    assert chamfer_distance_matrix(bunched[None], even[None])[0, 0] > 1.5
    res = map_ap_metrics([(vmap([(DIV, bunched)]), vmap([(DIV, even)]))])
    assert res["AP_divider@0.5"] == 1.0


# --- average precision ------------------------------------------------------------------


def test_average_precision_hand_worked():
    # [TP, FP, TP] with 2 GT: precision 1, 1/2, 2/3 at recall 1/2, 1/2, 1. The envelope
    # gives 1 on (0, 1/2] and 2/3 on (1/2, 1]: AP = 1/2 * 1 + 1/2 * 2/3 = 5/6.
    assert average_precision(np.array([True, False, True]), 2) == pytest.approx(5 / 6)
    # [FP, TP, TP] with 2 GT: precision 0, 1/2, 2/3 at recall 0, 1/2, 1. The envelope
    # lifts the 1/2 to 2/3: AP = 1/2 * 2/3 + 1/2 * 2/3 = 2/3 (7/12 without the envelope).
    assert average_precision(np.array([False, True, True]), 2) == pytest.approx(2 / 3)
    # Half the GT found at precision 1, the rest never: recall stops at 1/2 -> AP 1/2.
    assert average_precision(np.array([True]), 2) == pytest.approx(0.5)
    assert average_precision(np.array([True, True]), 2) == 1.0
    assert average_precision(np.array([1, 0, 1]), 2) == pytest.approx(5 / 6)


def test_average_precision_empty_and_no_ground_truth():
    assert average_precision(np.zeros(0, bool), 3) == 0.0
    assert average_precision(np.zeros(4, bool), 3) == 0.0
    assert math.isnan(average_precision(np.zeros(2, bool), 0))


# --- matching ---------------------------------------------------------------------------


def test_two_predictions_cannot_both_match_one_ground_truth():
    dist = np.array([[0.1], [0.1]])
    tp = match_frame(dist, np.array([0.8, 0.9]))
    np.testing.assert_array_equal(tp, [[False] * 3, [True] * 3])  # the higher score wins
    # Through the accumulator: GT A duplicated (0.9, 0.8), GT B found at 0.7. Ranked
    # TP, FP, TP with 2 GT -> AP = 5/6 at every threshold (1.0 if both copies matched).
    a, b = segment(-1.75, -30, -1.75, 30), segment(1.75, -30, 1.75, 30)
    pred = vmap([(DIV, a), (DIV, a), (DIV, b)], scores=[0.9, 0.8, 0.7])
    res = map_ap_metrics([(pred, vmap([(DIV, a), (DIV, b)]))], classes=[DIV])
    for t in (0.5, 1.0, 1.5):
        assert res[f"AP_divider@{t}"] == pytest.approx(5 / 6)


def test_maptr_matching_versus_best_unmatched():
    # Both predictions are nearest to GT 0; the second is also within 1.0 m of GT 1.
    dist = np.array([[0.1, 0.9], [0.4, 0.8]])
    scores = np.array([0.9, 0.8])
    maptr = match_frame(dist, scores, (0.5, 1.0), matching="maptr")
    np.testing.assert_array_equal(maptr, [[True, True], [False, False]])
    fallback = match_frame(dist, scores, (0.5, 1.0), matching="best_unmatched")
    np.testing.assert_array_equal(fallback, [[True, True], [False, True]])


def test_distance_equal_to_threshold_matches():
    np.testing.assert_array_equal(match_frame(np.array([[0.5]]), np.ones(1), (0.5,)), [[True]])


# --- accumulator ------------------------------------------------------------------------


def test_ground_truth_against_itself_is_perfect():
    acc = MapAPAccumulator()
    for offset in (0.0, 3.0, -40.0):
        acc.add(vmap(scene(offset)), vmap(scene(offset)))  # no scores -> 1.0
    res = acc.compute()
    assert set(res) == set(map_ap_keys())
    assert all(v == 1.0 for v in res.values()), res
    assert acc.num_gt == {"divider": 6, "boundary": 6, "ped_crossing": 3}
    with_ctr = map_ap_metrics([(vmap(scene()), vmap(scene()))], classes=[*MAP_AP_CLASSES, CTR])
    assert with_ctr["AP_centerline"] == 1.0 and with_ctr["mAP"] == 1.0


def test_unscored_predictions_rank_as_score_one():
    # Frame 1: an unscored prediction (score 1.0) with no divider GT, a false positive.
    # Frame 2: a TP at score 0.5. Ranked FP, TP with 1 GT -> AP = 1/2 (1 if "no score"
    # ranked below 0.5).
    line = [(DIV, segment(0, 0, 0, 20))]
    frames = [(vmap(line), vmap([])), (vmap(line, scores=[0.5]), vmap(line))]
    assert map_ap_metrics(frames, classes=[DIV])["AP_divider"] == pytest.approx(0.5)


def test_shift_of_0_7_m_is_a_miss_at_0_5_only():
    # Dividers moved 0.7 m sideways: every resampled point is 0.7 m from its partner, so
    # Chamfer = 0.7 > 0.5 (FP) but <= 1.0 and 1.5 (TP). Other classes stay exact.
    gt = scene()
    res = map_ap_metrics([(vmap(shifted(gt, DIV, 0.7)), vmap(gt))])
    assert res["AP_divider@0.5"] == 0.0
    assert res["AP_divider@1.0"] == 1.0 and res["AP_divider@1.5"] == 1.0
    assert res["AP_divider"] == pytest.approx(2 / 3)
    for name in ("boundary", "ped_crossing"):
        assert res[f"AP_{name}"] == 1.0
    assert res["mAP@0.5"] == pytest.approx(2 / 3)
    assert res["mAP"] == pytest.approx((2 / 3 + 1 + 1) / 3)


def test_ranking_across_frames_matters():
    # Frame 1 has a divider GT the prediction finds (score 0.5); frame 2 has no divider GT
    # and a confident false positive (score 0.9). Ranked FP, TP with 1 GT: precision 0, 1/2
    # at recall 0, 1 -> envelope 1/2 on (0, 1] -> AP = 1/2. With the scores swapped (TP
    # first) AP = 1.
    gt1, gt2 = [(DIV, segment(0, 0, 0, 20))], []
    tp_pred = vmap(gt1, scores=[0.5])
    fp_pred = vmap([(DIV, segment(20, 0, 20, 20))], scores=[0.9])
    res = map_ap_metrics([(tp_pred, vmap(gt1)), (fp_pred, vmap(gt2))], classes=[DIV])
    assert res["AP_divider"] == pytest.approx(0.5)
    low_fp = vmap([(DIV, segment(20, 0, 20, 20))], scores=[0.1])
    res = map_ap_metrics([(tp_pred, vmap(gt1)), (low_fp, vmap(gt2))], classes=[DIV])
    assert res["AP_divider"] == 1.0


def test_prediction_of_another_class_does_not_match():
    line = segment(0, 0, 0, 20)
    frames = [(vmap([(BND, line)]), vmap([(DIV, line)]))]
    for variant in AP_VARIANTS:
        res = map_ap_metrics(frames, classes=[DIV, BND], variant=variant)
        assert res["AP_divider"] == 0.0 and res["mAP"] == 0.0
    assert map_ap_metrics(frames, classes=[DIV, BND])["AP_boundary"] == 0.0
    pairs = map_ap_metrics(frames, classes=[DIV, BND], variant="all-pairs")
    assert math.isnan(pairs["AP_boundary"])


def test_empty_predictions_give_zero():
    acc = MapAPAccumulator()
    acc.add(VectorMap.empty(), vmap(scene()))
    res = acc.compute()
    assert all(v == 0.0 for v in res.values()), res
    assert acc.num_pred == {"divider": 0, "boundary": 0, "ped_crossing": 0}


def test_class_without_ground_truth_counts_zero_for_maptr_and_is_left_out_for_all_pairs():
    # Dividers and boundaries found perfectly, no crossing in the GT (the predicted one is a
    # lone FP). MapTR's headline: crossing AP 0, mAP = (1 + 1 + 0) / 3 at every threshold.
    # All-pairs: crossing NaN, mAP over the two classes with GT = 1.
    gt = [e for e in scene() if e[0] != PED]
    pred = vmap(scene(), scores=np.linspace(1, 0.5, 6))
    maptr = map_ap_metrics([(pred, vmap(gt))])
    assert all(maptr[map_ap_key(PED, t)] == 0.0 for t in (0.5, 1.0, 1.5, None))
    assert maptr["AP_divider"] == 1.0 and maptr["AP_boundary"] == 1.0
    for t in (0.5, 1.0, 1.5, None):
        assert maptr[map_ap_key(None, t)] == pytest.approx(2 / 3)
    pairs = map_ap_metrics([(pred, vmap(gt))], variant="all-pairs")
    assert all(math.isnan(pairs[map_ap_key(PED, t)]) for t in (0.5, 1.0, 1.5, None))
    assert pairs["AP_divider"] == 1.0 and pairs["AP_boundary"] == 1.0
    assert pairs["mAP"] == 1.0 and pairs["mAP@0.5"] == 1.0
    assert all(v == 0.0 for v in MapAPAccumulator().compute().values())
    nothing = MapAPAccumulator(variants=["all-pairs"]).compute()
    assert all(math.isnan(v) for v in nothing.values())


def _noisy_frames(seed, n_frames=6):
    rng = np.random.default_rng(seed)
    frames = []
    for _ in range(n_frames):
        gt = [(c, p + rng.normal(0, 0.3, p.shape)) for c, p in scene(rng.uniform(-10, 10))]
        pred = [(c, p + rng.normal(0, 0.2, 2) + rng.normal(0, 0.1, p.shape)) for c, p in gt]
        junk = [segment(*rng.uniform(-30, 30, 4)) for _ in range(3)]
        pred += [(MapClass(int(rng.integers(3))), line) for line in junk]
        frames.append((pred, gt, rng.uniform(0, 1, len(pred))))
    return frames


def test_random_maps_invariants():
    frames = _noisy_frames(3)
    res = map_ap_metrics((vmap(p, s), vmap(g)) for p, g, s in frames)
    assert all(0.0 <= v <= 1.0 for v in res.values()), res
    for name in ("divider", "boundary", "ped_crossing"):
        aps = [res[f"AP_{name}@{t}"] for t in (0.5, 1.0, 1.5)]
        assert aps == sorted(aps)  # a looser threshold never lowers AP (MapTR rule)
        assert res[f"AP_{name}"] == pytest.approx(np.mean(aps))
    # A rigid motion of every map, or shuffling the elements of each frame, changes nothing.
    c, s = np.cos(0.7), np.sin(0.7)
    rot = np.array([[c, -s], [s, c]])

    def move(elements):
        return [(k, p @ rot.T + [12.0, -5.0]) for k, p in elements]

    moved = map_ap_metrics((vmap(move(p), s), vmap(move(g))) for p, g, s in frames)
    rng = np.random.default_rng(4)
    shuffled_frames = []
    for p, g, s in frames:
        perm = rng.permutation(len(p))
        shuffled_frames.append((vmap([p[i] for i in perm], s[perm]), vmap(g[::-1])))
    shuffled = map_ap_metrics(shuffled_frames)
    for key, value in res.items():
        assert moved[key] == pytest.approx(value)
        assert shuffled[key] == pytest.approx(value)


def test_accumulator_reset_and_function_agree():
    frames = [(vmap(p, s), vmap(g)) for p, g, s in _noisy_frames(5, 3)]
    acc = MapAPAccumulator()
    acc.add(*frames[0])
    acc.reset()
    for f in frames:
        acc.add(*f)
    assert acc.num_frames == 3
    assert acc.compute() == pytest.approx(map_ap_metrics(frames))


def test_keys():
    assert map_ap_key(DIV, 1.0) == "AP_divider@1.0"
    assert map_ap_key(PED) == "AP_ped_crossing"
    assert map_ap_key(None, 1.5) == "mAP@1.5" and map_ap_key(None) == "mAP"
    assert map_ap_keys([DIV], [0.5]) == ("AP_divider@0.5", "AP_divider", "mAP@0.5", "mAP")


# --- MapTR's buffer pre-filter (the "maptr" variant) ------------------------------------


def polyline(*vertices):
    return np.array(vertices, float)


def test_issue_case_chamfer_0_6_but_buffers_apart_scores_zero():
    # GT (0,0)-(1,0) and prediction (1.1,0)-(2.1,0), resampled to 100 points: each
    # prediction point's nearest GT point is (1,0) and each GT point's is (1.1,0), so
    # Chamfer = (mean(x - 1) + mean(1.1 - x)) / 2 = 0.6. Their flat-capped 2 m buffers are
    # the boxes [0,1] x [-2,2] and [1.1,2.1] x [-2,2], 0.1 m apart: MapTR never scores the
    # pair, so AP 0 at every threshold. All pairs: FP at 0.5 m, TP at 1.0 and 1.5 m.
    gt, pred = segment(0, 0, 1, 0), segment(1.1, 0, 2.1, 0)
    g, p = resample_polylines(gt[None]), resample_polylines(pred[None])
    np.testing.assert_allclose(chamfer_distance_matrix(p, g), [[0.6]])
    assert chamfer_distance_matrix(p, g, buffer_radius=2.0)[0, 0] == np.inf
    frames = [(vmap([(DIV, pred)]), vmap([(DIV, gt)]))]
    maptr = map_ap_metrics(frames, classes=[DIV])
    assert [maptr[f"AP_divider@{t}"] for t in (0.5, 1.0, 1.5)] == [0.0, 0.0, 0.0]
    pairs = map_ap_metrics(frames, classes=[DIV], variant="all-pairs")
    assert [pairs[f"AP_divider@{t}"] for t in (0.5, 1.0, 1.5)] == [0.0, 1.0, 1.0]
    # With MapTR's three classes and no boundary or crossing GT: all-pairs mAP = 2/3 over
    # the divider alone, MapTR's mAP = 0 (its two absent classes count 0 as well).
    assert map_ap_metrics(frames, variant="all-pairs")["mAP"] == pytest.approx(2 / 3)
    assert map_ap_metrics(frames)["mAP"] == 0.0


def test_touching_buffers_are_scored():
    # Prediction (1,0)-(2,0) against GT (0,0)-(1,0): the boxes [0,1] and [1,2] share the
    # edge x = 1 (shapely's intersects counts touching). Chamfer = (0.5 + 0.5) / 2 = 0.5,
    # so a TP at every threshold (a distance equal to the threshold matches).
    frames = [(vmap([(DIV, segment(1, 0, 2, 0))]), vmap([(DIV, segment(0, 0, 1, 0))]))]
    res = map_ap_metrics(frames, classes=[DIV])
    assert [res[f"AP_divider@{t}"] for t in (0.5, 1.0, 1.5)] == [1.0, 1.0, 1.0]


def test_zero_length_polylines_match_only_in_all_pairs():
    # A point-like GT and the same point predicted: Chamfer 0, but an empty buffer.
    dot = np.full((MAP_POINTS, 2), 5.0)
    frames = [(vmap([(DIV, dot)]), vmap([(DIV, dot)]))]
    assert map_ap_metrics(frames, classes=[DIV], variant="all-pairs")["AP_divider"] == 1.0
    assert map_ap_metrics(frames, classes=[DIV])["AP_divider"] == 0.0
    assert not buffers_meet(dot, segment(4, 5, 6, 5)) and len(buffer_pieces(dot)) == 0


def test_buffer_is_a_2_m_radius_band_with_flat_ends():
    a = polyline((0, 0), (10, 0))
    # Side by side: the two 2 m half-widths add up to 4 m.
    assert buffers_meet(a, polyline((0, 3.9), (10, 3.9)))
    assert buffers_meet(a, polyline((0, 4.0), (10, 4.0)))  # touching
    assert not buffers_meet(a, polyline((0, 4.1), (10, 4.1)))
    # End to end, flat caps: the ends are 3.04 m apart (round 2 m caps would meet), but the
    # bands cover x in [0, 1] and [1.5, 2.5]; moved back to x = 0.9 they overlap.
    short = polyline((0, 0), (1, 0))
    assert not buffers_meet(short, polyline((1.5, 3), (2.5, 3)))
    assert buffers_meet(short, polyline((0.9, 3), (2.0, 3)))
    assert buffers_meet(short, polyline((0.9, 3.9), (2.0, 3.9)))
    assert not buffers_meet(short, polyline((0.9, 4.1), (2.0, 4.1)))


def _rotated(points, angle, shift=(0.0, 0.0), mirror=False):
    c, s = np.cos(angle), np.sin(angle)
    pts = np.asarray(points, float) * ([1.0, -1.0] if mirror else [1.0, 1.0])
    return pts @ np.array([[c, -s], [s, c]]).T + shift


@pytest.mark.parametrize("mirror", [False, True])
def test_mitre_join_reaches_the_corner_of_a_right_angle(mirror):
    # Left turn at (10,0): the outer mitre is the square [10,12] x [-2,0], its corner (12,-2)
    # 2 sqrt(2) = 2.83 m from the vertex along d = (1,-1)/sqrt(2); the rectangles reach only
    # sqrt(2) along d and a round join 2. A segment along d whose flat-capped buffer starts
    # D m along d meets it iff D <= 2.83. Mirrored (a right turn) the same holds.
    corner = _rotated([(0, 0), (10, 0), (10, 10)], 0.0, mirror=mirror)
    d = np.array([1.0, -1.0]) / np.sqrt(2) * ([1.0, -1.0] if mirror else [1.0, 1.0])
    for reach, meets in ((2.7, True), (2.95, False)):
        b = np.array([10.0, 0.0]) + np.outer([reach, reach + 5.0], d)
        assert buffers_meet(corner, b) is meets, reach


def test_limited_mitre_is_cut_at_five_radii():
    # Hairpin (0,-1) -> (10,0) -> (0,1): the offset lines meet 2 / cos(turn / 2) = 20.1 m
    # beyond the vertex (mitre ratio 10.05 > 5), so the mitre is cut at 5 x 2 = 10 m: x = 20.
    # A short vertical segment at x0 has the band [x0 - 2, x0 + 2]: meets iff x0 <= 22.
    hairpin = polyline((0, -1), (10, 0), (0, 1))
    assert buffers_meet(hairpin, polyline((21.9, -0.1), (21.9, 0.1)))
    assert not buffers_meet(hairpin, polyline((22.1, -0.1), (22.1, 0.1)))
    # An exact reversal gets no mitre (GEOS bevels it): the band stops at x = 10.
    reversal = polyline((0, 0), (10, 0), (5, 0))
    assert buffers_meet(reversal, polyline((11.9, -0.1), (11.9, 0.1)))
    assert not buffers_meet(reversal, polyline((12.1, -0.1), (12.1, 0.1)))


def test_convex_pieces_meet_uses_every_edge_normal():
    square = polyline((0, 0), (1, 0), (1, 1), (0, 1))[None]
    assert convex_pieces_meet(square, square + 1.0)[0]  # corners touch at (1, 1)
    assert not convex_pieces_meet(square, square + [1.001, 0])[0]
    # Only the triangle's hypotenuse x + y = 1 separates it from [0.6, 1.6]^2 (min x + y =
    # 1.2): the bounding boxes overlap, the polygons do not.
    triangle = polyline((0, 0), (1, 0), (0, 1), (0, 1))[None]
    assert not convex_pieces_meet(triangle, square + 0.6)[0]
    assert convex_pieces_meet(triangle, square + 0.45)[0]


def test_buffer_test_is_symmetric_and_invariant_to_rigid_motion():
    rng = np.random.default_rng(7)
    lines = [np.cumsum(rng.normal(0, 3, (int(rng.integers(2, 6)), 2)), axis=0) for _ in range(24)]
    pairs = [(lines[i], lines[i + 1]) for i in range(0, 24, 2)]
    results = [buffers_meet(a, b) for a, b in pairs]
    assert 0 < sum(results) < len(results)  # both outcomes occur
    for (a, b), meets in zip(pairs, results):
        assert buffers_meet(b, a) is meets
        assert buffers_meet(a[::-1], b) is meets
        for mirror in (False, True):
            moved = [_rotated(x, 1.1, (30.0, -7.0), mirror) for x in (a, b)]
            assert buffers_meet(*moved) is meets


def test_buffers_meet_matrix_tests_only_the_asked_pairs():
    a = np.stack([segment(0, 0, 1, 0, 10), segment(0, 10, 1, 10, 10)])
    b = np.stack([segment(1.5, 0, 2, 0, 10), segment(0, 3, 1, 3, 10), segment(0, 9, 1, 9, 10)])
    asked = np.array([[True, True, True], [True, True, False]])
    # 0.5 m end to end, 3 m side by side, 9 m; 10 m, 7 m, and 1 m side by side (not asked).
    expected = np.array([[False, True, False], [False, False, False]])
    np.testing.assert_array_equal(buffers_meet_matrix(a, b, asked), expected)
    assert buffers_meet(a[1], b[2])


def test_variants_kept_together_equal_separate_runs():
    frames = [(vmap(p, s), vmap(g)) for p, g, s in _noisy_frames(8, 3)]
    # The issue's case as an extra frame makes the variants differ.
    frames.append((vmap([(DIV, segment(1.1, 0, 2.1, 0))]), vmap([(DIV, segment(0, 0, 1, 0))])))
    acc = MapAPAccumulator(variants=AP_VARIANTS)
    for f in frames:
        acc.add(*f)
    for variant in AP_VARIANTS:
        assert acc.compute(variant) == pytest.approx(map_ap_metrics(frames, variant=variant))
    assert acc.compute() == acc.compute("maptr")
    assert acc.compute("maptr")["AP_divider@1.0"] < acc.compute("all-pairs")["AP_divider@1.0"]


# --- bad input --------------------------------------------------------------------------


def test_bad_inputs():
    good = vmap(scene())
    pts, cls, ids = good.points, good.classes, good.instance_ids
    cases = [
        (lambda: chamfer_distance_matrix(np.zeros((2, 5, 3)), np.zeros((1, 5, 2))),
         r"pred_points must have shape \(M, P, 2\)"),
        (lambda: chamfer_distance_matrix(np.zeros((2, 5, 2)), np.zeros((5, 2))),
         r"gt_points must have shape \(M, P, 2\)"),
        (lambda: chamfer_distance_matrix(np.zeros((1, 2, 2)), np.zeros((1, 2, 2)), max_distance=0),
         "max_distance must be a finite distance > 0"),
        (lambda: resample_polylines(np.zeros((2, 1, 2))), r"P >= 2 vertices"),
        (lambda: resample_polylines(np.zeros((2, 4, 2)), 1), "num_points must be an integer >= 2"),
        (lambda: resample_polylines(np.full((1, 4, 2), np.nan)), "must be finite"),
        (lambda: average_precision(np.zeros((2, 2), bool), 1), "tp must be a 1-D array"),
        (lambda: average_precision(np.array([0.5]), 1), "bool .* true-positive flags"),
        (lambda: average_precision(np.ones(3, bool), 2), "3 true positives but .* num_gt=2"),
        (lambda: average_precision(np.ones(1, bool), -1), "num_gt must be an integer >= 0"),
        (lambda: match_frame(np.zeros((2, 1)), np.zeros(3)), r"distances must be \(P, G\)"),
        (lambda: match_frame(np.zeros((1, 1)), np.zeros(1), (0.0,)), "thresholds must be .* > 0 m"),
        (lambda: match_frame(np.zeros((1, 1)), np.zeros(1), matching="hungarian"),
         "unknown matching 'hungarian'; accepted: maptr, best_unmatched"),
        (lambda: MapAPAccumulator(thresholds=(0.5, -1.0)), "thresholds must be .* > 0 m"),
        (lambda: MapAPAccumulator(thresholds=()), "thresholds must be a non-empty"),
        (lambda: MapAPAccumulator(thresholds=(1.0, 1.0)), "thresholds must be distinct"),
        (lambda: MapAPAccumulator(classes=(DIV, 9)), "unknown map class 9; accepted: DIVIDER=0"),
        (lambda: MapAPAccumulator(classes=()), "at least one MapClass"),
        (lambda: MapAPAccumulator(classes=(DIV, DIV)), "classes must be distinct"),
        (lambda: MapAPAccumulator(num_points=1), "num_points must be an integer >= 2"),
        (lambda: MapAPAccumulator(variants=("maptr", "nearest")),
         "unknown AP variant 'nearest'; accepted: maptr, all-pairs"),
        (lambda: MapAPAccumulator(variants="maptr"), "variants must be a sequence"),
        (lambda: MapAPAccumulator(variants=("maptr", "maptr")), "distinct AP variants"),
        (lambda: MapAPAccumulator(variants=()), "distinct AP variants, at least one"),
        (lambda: MapAPAccumulator().compute("all-pairs"),
         "AP variant 'all-pairs' was not kept; this accumulator keeps maptr"),
        (lambda: map_ap_metrics([], variant="MapTR"), "unknown AP variant 'MapTR'"),
        (lambda: chamfer_distance_matrix(np.zeros((1, 2, 2)), np.zeros((1, 2, 2)), buffer_radius=-2),
         "buffer_radius must be a finite distance > 0"),
        (lambda: buffer_pieces(np.zeros((3, 2)), radius=0.0), "radius must be a finite distance"),
        (lambda: buffer_pieces(np.zeros((3, 2)), mitre_limit=0.5), "mitre_limit must be .* >= 1"),
        (lambda: buffer_pieces(np.zeros((3, 3))), r"line must have shape \(P, 2\)"),
        (lambda: MapAPAccumulator().add(pts, good), "pred must be a bevenv.types.VectorMap"),
        (lambda: MapAPAccumulator().add(VectorMap(pts[..., :1], cls, ids), good),
         r"pred.points must have shape \(M, P, 2\)"),
        (lambda: MapAPAccumulator().add(good, VectorMap(pts, cls[:3], ids)),
         r"gt.classes must be an integer array of shape \(M,\) = \(6,\)"),
        (lambda: MapAPAccumulator().add(VectorMap(pts, cls + 4, ids), good),
         r"pred.classes holds unknown map class\(es\) \[4, 5, 6, 7\]"),
        (lambda: MapAPAccumulator().add(VectorMap(pts, cls, ids, np.ones(2)), good),
         r"pred.scores must have shape \(M,\) = \(6,\)"),
        (lambda: MapAPAccumulator().add(VectorMap(pts, cls, ids, np.full(6, np.nan)), good),
         "pred.scores must be finite"),
    ]
    for call, message in cases:
        with pytest.raises(ValueError, match=message):
            call()
