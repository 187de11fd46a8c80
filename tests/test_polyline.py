import numpy as np

from bevenv import polyline


def test_resample_even_spacing_keeps_ends():
    line = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    out = polyline.resample(line, 21)
    np.testing.assert_allclose(out[[0, -1]], line[[0, -1]])
    np.testing.assert_allclose(np.linalg.norm(np.diff(out, axis=0), axis=1), 1.0, atol=1e-9)
    np.testing.assert_allclose(out[10], [10.0, 0.0])


def test_resample_ragged_matches_one_by_one():
    rng = np.random.default_rng(1)
    lines = [np.cumsum(rng.normal(size=(n, 2)), axis=0) for n in (2, 5, 9)]
    pts = np.concatenate(lines)
    owner = np.concatenate([np.full(len(l), i) for i, l in enumerate(lines)])
    batch = polyline.resample_ragged(pts, owner, 20)
    for i, line in enumerate(lines):
        np.testing.assert_allclose(batch[i], polyline.resample(line, 20), atol=1e-9)


def test_clip_interpolates_at_the_box_edge():
    line = np.array([[-20.0, 0.0], [20.0, 0.0]])
    pts, piece, source = polyline.clip_ragged_to_box(line, np.zeros(2, int), (-15, 15, -30, 30))
    np.testing.assert_allclose(pts, [[-15.0, 0.0], [15.0, 0.0]])
    assert piece.tolist() == [0, 0] and source.tolist() == [0]


def test_clip_leaving_and_reentering_gives_two_pieces():
    # Up the box, out over the top, and back down again.
    line = np.array([[0.0, 0.0], [0.0, 40.0], [5.0, 40.0], [5.0, 0.0]])
    pts, piece, source = polyline.clip_ragged_to_box(line, np.zeros(4, int), (-15, 15, -30, 30))
    assert piece.max() == 1 and source.tolist() == [0, 0]
    np.testing.assert_allclose(pts[piece == 0], [[0.0, 0.0], [0.0, 30.0]])
    np.testing.assert_allclose(pts[piece == 1], [[5.0, 30.0], [5.0, 0.0]])


def test_clip_outside_and_min_length():
    line = np.array([[20.0, 0.0], [30.0, 0.0], [0.0, 29.5], [0.0, 30.5]])
    owner = np.array([0, 0, 1, 1])
    pts, piece, source = polyline.clip_ragged_to_box(line, owner, (-15, 15, -30, 30), min_length=1.0)
    assert len(pts) == 0 and len(source) == 0  # first outside, second only 0.5 m inside


def test_clip_polygon_area():
    square = np.array([[10.0, -5.0], [20.0, -5.0], [20.0, 5.0], [10.0, 5.0]])
    inside = polyline.clip_polygon_to_box(square, (-15, 15, -30, 30))
    x, y = inside[:, 0], inside[:, 1]
    area = 0.5 * abs(np.dot(x, np.roll(y, 1)) - np.dot(y, np.roll(x, 1)))
    assert np.isclose(area, 50.0)
    assert polyline.clip_polygon_to_box(square + 100, (-15, 15, -30, 30)) is None


def test_runs():
    assert polyline.runs(np.array([1, 1, 0, 1, 0, 0, 1], bool)) == [(0, 2), (3, 4), (6, 7)]
