import numpy as np

from bevenv import frames


def test_hand_worked_world_to_ego():
    # Ego at (10, 5) heading +x. In highway-env's y-down picture, +y is to the ego's right.
    m = frames.world_to_ego_matrix(np.array([10.0, 5.0]), 0.0)
    pts = frames.apply(m, np.array([[12.0, 5.0], [10.0, 7.0], [10.0, 3.0]]))
    np.testing.assert_allclose(pts, [[0.0, 2.0], [2.0, 0.0], [-2.0, 0.0]], atol=1e-12)
    # A heading pointing the same way as the ego is "forward" (pi/2) in the ego frame.
    assert np.isclose(frames.world_to_ego_heading(0.0, 0.0), np.pi / 2)
    # Turning right on screen (towards +y) is clockwise in the ego frame.
    assert frames.world_to_ego_heading(0.3, 0.0) < np.pi / 2


def test_round_trip_random_poses():
    rng = np.random.default_rng(0)
    for _ in range(20):
        xy, h = rng.normal(size=2) * 100, rng.uniform(-np.pi, np.pi)
        pts = rng.normal(size=(50, 2)) * 30
        there = frames.apply(frames.world_to_ego_matrix(xy, h), pts)
        back = frames.apply(frames.ego_to_world_matrix(xy, h), there)
        np.testing.assert_allclose(back, pts, atol=1e-9)
        headings = rng.uniform(-np.pi, np.pi, 10)
        yaw = frames.world_to_ego_heading(headings, h)
        np.testing.assert_allclose(np.cos(frames.ego_to_world_heading(yaw, h) - headings), 1.0, atol=1e-12)


def test_distances_preserved_and_heading_matches_motion():
    xy, h = np.array([3.0, -4.0]), 0.7
    m = frames.world_to_ego_matrix(xy, h)
    a, b = np.array([1.0, 2.0]), np.array([-5.0, 9.0])
    assert np.isclose(np.linalg.norm(frames.apply(m, a) - frames.apply(m, b)), np.linalg.norm(a - b))
    # A vehicle moving along its heading moves along its ego-frame yaw.
    heading = 1.9
    step = frames.apply(m, xy + [np.cos(heading), np.sin(heading)]) - frames.apply(m, xy)
    yaw = frames.world_to_ego_heading(heading, h)
    np.testing.assert_allclose(step, [np.cos(yaw), np.sin(yaw)], atol=1e-12)


def test_relative_pose_composes():
    p0, p1 = np.array([0.0, 0.0, 0.2]), np.array([5.0, 1.0, 0.5])
    world = np.array([[7.0, -2.0]])
    in0 = frames.apply(frames.world_to_ego_matrix(p0[:2], p0[2]), world)
    in1 = frames.apply(frames.world_to_ego_matrix(p1[:2], p1[2]), world)
    np.testing.assert_allclose(frames.apply(frames.relative_pose(p0, p1), in0), in1, atol=1e-12)
