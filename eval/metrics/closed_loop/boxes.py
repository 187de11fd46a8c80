"""Oriented boxes in the plane: corners and a vectorised overlap test (separating axes).

Frame-agnostic: any 2-D frame in which a heading ``h`` points along ``(cos h, sin h)``
(highway-env's world frame and bevenv's ego frame both qualify). A box is its centre,
heading, length (along the heading) and width. Every function broadcasts over leading
dimensions, so one call tests all candidates x agents x modes x time steps.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray


def box_axes(heading: ArrayLike) -> tuple[NDArray, NDArray]:
    """(..., 2) forward and side unit vectors of boxes with the given headings."""
    h = np.asarray(heading, np.float64)
    f = np.stack([np.cos(h), np.sin(h)], -1)
    s = np.stack([-np.sin(h), np.cos(h)], -1)
    return f, s


def box_corners(center: ArrayLike, heading: ArrayLike, length: ArrayLike, width: ArrayLike) -> NDArray:
    """(..., 4, 2) corners: front/+side, rear/+side, rear/-side, front/-side."""
    c = np.asarray(center, np.float64)
    f, s = box_axes(heading)
    hl = (np.asarray(length, np.float64) / 2)[..., None]
    hw = (np.asarray(width, np.float64) / 2)[..., None]
    signs = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], np.float64)
    return c[..., None, :] + signs[:, 0, None] * (f * hl)[..., None, :] + signs[:, 1, None] * (s * hw)[..., None, :]


def boxes_overlap(c1: ArrayLike, h1: ArrayLike, l1: ArrayLike, w1: ArrayLike,
                  c2: ArrayLike, h2: ArrayLike, l2: ArrayLike, w2: ArrayLike) -> NDArray[np.bool_]:
    """Whether box 1 and box 2 intersect (touching counts), broadcast over leading dims.

    Separating-axis test over the four edge normals; exact for rectangles, and valid for
    degenerate ones (a zero width makes a box a segment, as nuPlan's front-bumper test needs).
    """
    c1, c2 = np.asarray(c1, np.float64), np.asarray(c2, np.float64)
    f1, s1 = box_axes(h1)
    f2, s2 = box_axes(h2)
    hl1, hw1 = np.asarray(l1, np.float64) / 2, np.asarray(w1, np.float64) / 2
    hl2, hw2 = np.asarray(l2, np.float64) / 2, np.asarray(w2, np.float64) / 2
    d = c2 - c1
    dot = lambda a, b: (a * b).sum(-1)
    separated = np.zeros(np.broadcast_shapes(d.shape[:-1], np.shape(hl1), np.shape(hl2), f1.shape[:-1], f2.shape[:-1]), bool)
    for axis in (f1, s1, f2, s2):
        r1 = hl1 * np.abs(dot(f1, axis)) + hw1 * np.abs(dot(s1, axis))
        r2 = hl2 * np.abs(dot(f2, axis)) + hw2 * np.abs(dot(s2, axis))
        separated |= np.abs(dot(d, axis)) > r1 + r2 + 1e-9
    return ~separated


def bearing_angle(center: ArrayLike, heading: ArrayLike, other: ArrayLike) -> NDArray:
    """|angle| (radians, in [0, pi]) between a box's heading and the direction to ``other``."""
    c, o = np.asarray(center, np.float64), np.asarray(other, np.float64)
    d = o - c
    h = np.asarray(heading, np.float64)
    return np.abs((np.arctan2(d[..., 1], d[..., 0]) - h + np.pi) % (2 * np.pi) - np.pi)
