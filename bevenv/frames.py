"""World <-> ego frame conversion: the only place where highway-env's axes are touched.

highway-env's world frame is drawn with y pointing down the screen and headings measured
from +x towards +y. A vehicle with heading h moves along f = (cos h, sin h) and its right
side points along r = (-sin h, cos h) (clockwise on screen). The ego frame is x = right,
y = forward, z = up, so a world point p maps to ((p - p0) . r0, (p - p0) . f0). This is a
reflection of the world frame (determinant -1) because highway-env's top-down view is a
left-handed picture of a right-handed ground.

Headings in the ego frame are counter-clockwise from +x (the ego now has pi/2).
"""

from __future__ import annotations

import numpy as np


def wrap_angle(angle: np.ndarray | float) -> np.ndarray:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def world_to_ego_matrix(ego_xy: np.ndarray, ego_heading: float) -> np.ndarray:
    """(3, 3) homogeneous matrix taking world (x, y, 1) to ego (x, y, 1)."""
    c, s = np.cos(ego_heading), np.sin(ego_heading)
    rot = np.array([[-s, c], [c, s]])  # rows: the ego's right and forward axes
    m = np.eye(3)
    m[:2, :2] = rot
    m[:2, 2] = -rot @ np.asarray(ego_xy, np.float64)
    return m


def ego_to_world_matrix(ego_xy: np.ndarray, ego_heading: float) -> np.ndarray:
    """(3, 3) inverse of :func:`world_to_ego_matrix`."""
    c, s = np.cos(ego_heading), np.sin(ego_heading)
    rot = np.array([[-s, c], [c, s]])  # symmetric and orthogonal: its own inverse
    m = np.eye(3)
    m[:2, :2] = rot
    m[:2, 2] = np.asarray(ego_xy, np.float64)
    return m


def apply(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (3, 3) homogeneous 2-D transform to points of shape (..., 2)."""
    points = np.asarray(points)
    out = points @ matrix[:2, :2].T + matrix[:2, 2]
    return out.astype(points.dtype if points.dtype.kind == "f" else np.float64, copy=False)


def rotate(matrix: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """Apply only the linear part of a transform (for velocities and directions)."""
    vectors = np.asarray(vectors)
    return (vectors @ matrix[:2, :2].T).astype(vectors.dtype, copy=False)


def world_to_ego_heading(heading: np.ndarray, ego_heading: float) -> np.ndarray:
    """World heading (highway-env) to ego-frame yaw (counter-clockwise from +x)."""
    return wrap_angle(np.pi / 2 - (np.asarray(heading) - ego_heading))


def ego_to_world_heading(yaw: np.ndarray, ego_heading: float) -> np.ndarray:
    """Inverse of :func:`world_to_ego_heading`."""
    return wrap_angle(np.pi / 2 - np.asarray(yaw) + ego_heading)


def relative_pose(prev_pose: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(3, 3) transform taking points in the ego frame at ``prev_pose`` to the ego frame
    at ``pose``; poses are world (x, y, heading). Temporal BEV models align memory with it."""
    to_world = ego_to_world_matrix(prev_pose[:2], prev_pose[2])
    return world_to_ego_matrix(pose[:2], pose[2]) @ to_world
