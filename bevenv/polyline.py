"""Pure, vectorised polyline geometry: resampling, clipping to a box, splitting runs.

A batch of polylines is stored "ragged": one (P, 2) point array plus an (P,) int array that
says which polyline each point belongs to, with each polyline's points contiguous.
"""

from __future__ import annotations

import cv2
import numpy as np

Box = tuple[float, float, float, float]  # xmin, xmax, ymin, ymax


def arc_length(points: np.ndarray) -> np.ndarray:
    """Cumulative arc length (n,) along an (n, 2) polyline, starting at 0."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def densify(points: np.ndarray, spacing: float) -> np.ndarray:
    """Resample a polyline at (at most) ``spacing`` metres, keeping both ends."""
    s = arc_length(points)
    n = max(2, int(np.ceil(s[-1] / spacing)) + 1)
    return resample(points, n)


def simplify(points: np.ndarray, tolerance: float) -> np.ndarray:
    """Douglas-Peucker: drop vertices while staying within ``tolerance`` metres."""
    if len(points) <= 2:
        return points
    # approxPolyDP works in float32: subtract the first point to keep precision far from 0.
    origin = points[0]
    local = (points - origin).astype(np.float32).reshape(-1, 1, 2)
    return cv2.approxPolyDP(local, tolerance, False)[:, 0, :].astype(np.float64) + origin


def resample(points: np.ndarray, num: int) -> np.ndarray:
    """Resample an (n, 2) polyline to ``num`` points evenly spaced by arc length."""
    s = arc_length(points)
    if s[-1] <= 0.0:
        return np.repeat(points[:1], num, axis=0)
    targets = np.linspace(0.0, s[-1], num)
    return np.stack([np.interp(targets, s, points[:, i]) for i in range(2)], axis=1)


def resample_ragged(points: np.ndarray, owner: np.ndarray, num: int) -> np.ndarray:
    """Resample each polyline of a ragged batch to ``num`` points: (L, num, 2).

    ``owner`` must be sorted (contiguous polylines), each with at least two points.
    """
    starts = np.flatnonzero(np.r_[True, owner[1:] != owner[:-1]])
    ends = np.r_[starts[1:], len(owner)]
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    seg[starts[1:] - 1] = 0.0  # no length across the jump between two polylines
    s = np.concatenate([[0.0], np.cumsum(seg)])
    s0, s1 = s[starts], s[ends - 1]
    targets = s0[:, None] + (s1 - s0)[:, None] * np.linspace(0.0, 1.0, num)[None, :]
    # Interpolate on the global, monotone arc length; the segment search stays inside each
    # polyline because the joining segments have zero length.
    idx = np.searchsorted(s, targets, side="right") - 1
    idx = np.clip(idx, starts[:, None], np.maximum(ends[:, None] - 2, starts[:, None]))
    ds = s[idx + 1] - s[idx]
    t = np.where(ds > 0, (targets - s[idx]) / np.where(ds > 0, ds, 1.0), 0.0)
    return points[idx] + t[..., None] * (points[idx + 1] - points[idx])


def clip_ragged_to_box(
    points: np.ndarray, owner: np.ndarray, box: Box, min_length: float = 0.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Clip a ragged batch of polylines to an axis-aligned box (Liang-Barsky per segment).

    Returns (points, piece, source): the clipped pieces as a ragged batch (``piece`` numbers
    them 0..L-1) and, for each piece, the index of the polyline it came from. A polyline that
    leaves and re-enters the box gives several pieces. Pieces shorter than ``min_length``
    metres are dropped.
    """
    empty = (np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros(0, np.int64))
    if len(points) < 2:
        return empty
    same = owner[1:] == owner[:-1]
    p0, p1 = points[:-1][same], points[1:][same]
    seg_owner = owner[:-1][same]
    seg_index = np.flatnonzero(same)
    d = p1 - p0
    xmin, xmax, ymin, ymax = box
    t0 = np.zeros(len(p0))
    t1 = np.ones(len(p0))
    visible = np.ones(len(p0), bool)
    with np.errstate(divide="ignore", invalid="ignore"):
        for p, q in (
            (-d[:, 0], p0[:, 0] - xmin),
            (d[:, 0], xmax - p0[:, 0]),
            (-d[:, 1], p0[:, 1] - ymin),
            (d[:, 1], ymax - p0[:, 1]),
        ):
            r = q / p
            t0 = np.where(p < 0, np.maximum(t0, r), t0)
            t1 = np.where(p > 0, np.minimum(t1, r), t1)
            visible &= ~((p == 0) & (q < 0))
    visible &= t0 < t1
    if not visible.any():
        return empty
    p0, p1, seg_owner, seg_index = p0[visible], p1[visible], seg_owner[visible], seg_index[visible]
    t0, t1, d = t0[visible], t1[visible], d[visible]
    a = p0 + t0[:, None] * d
    b = p0 + t1[:, None] * d
    # A segment continues the previous piece when it is the next segment of the same
    # polyline and both were unclipped at the shared vertex.
    continues = np.r_[
        False,
        (seg_index[1:] == seg_index[:-1] + 1)
        & (seg_owner[1:] == seg_owner[:-1])
        & (t1[:-1] >= 1.0)
        & (t0[1:] <= 0.0),
    ]
    piece_of_seg = np.cumsum(~continues) - 1
    starts = ~continues
    # Emit each piece's start point, then every segment's end point.
    n_out = len(a) + int(starts.sum())
    out = np.empty((n_out, 2))
    out_piece = np.empty(n_out, np.int64)
    pos = np.arange(len(a)) + np.cumsum(starts)  # where each segment's end point goes
    out[pos] = b
    out_piece[pos] = piece_of_seg
    out[pos[starts] - 1] = a[starts]
    out_piece[pos[starts] - 1] = piece_of_seg[starts]
    source = seg_owner[starts]
    if min_length > 0.0:
        seg_len = np.linalg.norm(b - a, axis=1)
        piece_len = np.bincount(piece_of_seg, weights=seg_len, minlength=len(source))
        keep = piece_len >= min_length
        if not keep.all():
            renumber = np.cumsum(keep) - 1
            point_keep = keep[out_piece]
            out, out_piece = out[point_keep], renumber[out_piece[point_keep]]
            source = source[keep]
    return out, out_piece, source


def clip_polygon_to_box(polygon: np.ndarray, box: Box) -> np.ndarray | None:
    """Sutherland-Hodgman: the part of a convex or simple (n, 2) polygon inside the box,
    as an open vertex list, or None when nothing remains."""
    xmin, xmax, ymin, ymax = box
    poly = np.asarray(polygon, np.float64)
    for axis, bound, keep_below in ((0, xmin, False), (0, xmax, True), (1, ymin, False), (1, ymax, True)):
        if len(poly) == 0:
            return None
        inside = poly[:, axis] <= bound if keep_below else poly[:, axis] >= bound
        out = []
        for i in range(len(poly)):
            cur, nxt = poly[i], poly[(i + 1) % len(poly)]
            cur_in, nxt_in = inside[i], inside[(i + 1) % len(poly)]
            if cur_in:
                out.append(cur)
            if cur_in != nxt_in:
                t = (bound - cur[axis]) / (nxt[axis] - cur[axis])
                out.append(cur + t * (nxt - cur))
        poly = np.array(out).reshape(-1, 2)
    return poly if len(poly) >= 3 else None


def runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Half-open (start, end) index ranges of the True runs of a 1-D bool array."""
    padded = np.r_[False, mask, False].astype(np.int8)
    edges = np.flatnonzero(np.diff(padded))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist()))


def offset(points: np.ndarray, distance: float | np.ndarray) -> np.ndarray:
    """Offset a polyline sideways; positive distance is to the right of travel in
    highway-env's world frame (its lateral axis)."""
    tangent = np.gradient(points, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    return points + np.asarray(distance).reshape(-1, 1) * normal
