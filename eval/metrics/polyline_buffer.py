"""Do two polylines' buffers meet? MapTR's pre-filter for Chamfer matching, in numpy.

MapTR's evaluation (``custom_polyline_score`` in its ``tpfp_chamfer.py``) scores a
prediction/ground-truth pair only when ``LineString(p).buffer(2.0, cap_style=flat,
join_style=mitre)`` of both intersect; the buffer distance is a radius, so each buffer is a
band 4 m wide, and the flat caps stop it at the polyline's ends. Shapely's default mitre limit
is 5. This module rebuilds that test without shapely.

A polyline's buffer of radius r is the union of convex pieces:

- per segment of non-zero length, the rectangle of the segment widened by r on each side and
  cut square at both ends (flat caps: the buffer does not reach past the ends);
- per turning vertex, on the outer side of the turn, the mitre: the kite between the vertex,
  the two offset ends and the point where the two offset lines meet; where that point lies
  further than ``mitre_limit * r`` from the vertex, the kite is cut by the line perpendicular
  to the bisector at that distance (a limited mitre). The inner side of a turn is covered by
  the two rectangles.

Two buffers intersect iff a piece of one meets a piece of the other; convex pieces are tested
with the separating-axis theorem, and touching counts, as in shapely's ``intersects``. A
zero-length polyline has an empty buffer and meets nothing.

Against GEOS (shapely's engine): like GEOS, no mitre is added where the two offset ends are
less than ``r / 1000`` apart (a turn under 0.06 degrees). GEOS also simplifies the input by up
to ``r / 100`` on the inner side of turns before offsetting, and older GEOS releases put the
corners of a limited mitre's bevel slightly inside the offset lines (turns over 157 degrees);
neither is copied, so a boundary case may differ by at most ``r / 100`` (2 cm for MapTR).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

MAPTR_BUFFER_RADIUS_M = 2.0  # MapTR's custom_tpfp_gen: buffer(linewidth=2.0), a radius
MAPTR_MITRE_LIMIT = 5.0  # shapely's default mitre_limit
_JOIN_MIN_SEPARATION = 1e-3  # GEOS adds no join where the offset ends are < r * 1e-3 apart
_NEAREST_FIRST = 64  # piece pairs tried first, nearest centres first: meeting buffers stop there
_PIECE_VERTICES = 5  # every piece padded to 5 vertices (rectangle 4, limited mitre 5)


def _left_normals(directions: FloatArray) -> FloatArray:
    return np.stack([-directions[:, 1], directions[:, 0]], axis=1)


def _mitre_pieces(
    corners: FloatArray,
    u0: FloatArray,
    u1: FloatArray,
    collinear: BoolArray,
    radius: float,
    mitre_limit: float,
) -> FloatArray:
    """(J, 5, 2) outer-side mitres at ``corners`` between unit directions u0 (in) and u1 (out);
    none where the segments are exactly collinear (GEOS: a reversal gets a bevel through the
    corner, which the two rectangles already cover)."""
    cos_turn = np.clip(np.sum(u0 * u1, axis=1), -1.0, 1.0)
    sin_half = np.sqrt((1.0 - cos_turn) / 2.0)
    separation = 2.0 * sin_half  # |offset end 0 - offset end 1| / r
    turning = ~collinear & (separation >= _JOIN_MIN_SEPARATION)
    v, u0, u1 = corners[turning], u0[turning], u1[turning]
    sin_half, cos_half = sin_half[turning], np.sqrt((1.0 + cos_turn[turning]) / 2.0)
    left_turn = u0[:, 0] * u1[:, 1] - u0[:, 1] * u1[:, 0] > 0
    outer = np.where(left_turn, -radius, radius)[:, None]  # right side of a left turn
    end0, start1 = v + outer * _left_normals(u0), v + outer * _left_normals(u1)
    # Along each offset line from its end: to the mitre point r tan(turn / 2), or to the cut
    # at mitre_limit * r along the bisector, whichever comes first. The ends sit r cos(turn/2)
    # along the bisector and the offset lines advance sin(turn/2) along it per metre.
    to_mitre = radius * sin_half / np.maximum(cos_half, np.finfo(np.float64).tiny)
    to_cut = radius * (mitre_limit - cos_half) / sin_half
    reach = np.minimum(to_mitre, to_cut)[:, None]
    return np.stack([v, end0, end0 + reach * u0, start1 - reach * u1, start1], axis=1)


def buffer_pieces(
    line: NDArray, radius: float = MAPTR_BUFFER_RADIUS_M, mitre_limit: float = MAPTR_MITRE_LIMIT
) -> FloatArray:
    """(K, 5, 2) convex pieces (vertices in order, padded by repeats) whose union is the
    flat-capped, mitre-joined buffer of the (P, 2) polyline ``line``; (0, 5, 2) when it has
    zero length."""
    if not (np.isfinite(radius) and radius > 0):
        raise ValueError(f"radius must be a finite distance > 0 m; got {radius!r}")
    if not (np.isfinite(mitre_limit) and mitre_limit >= 1):
        raise ValueError(f"mitre_limit must be a finite ratio >= 1; got {mitre_limit!r}")
    pts = np.asarray(line, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"line must have shape (P, 2); got {pts.shape}")
    step = np.diff(pts, axis=0)
    length = np.linalg.norm(step, axis=1)
    kept = length > 0  # a repeated vertex adds nothing; consecutive kept segments still share ends
    if not kept.any():
        return np.zeros((0, _PIECE_VERTICES, 2), np.float64)
    start, end, step = pts[:-1][kept], pts[1:][kept], step[kept]
    u = step / length[kept, None]
    side = radius * _left_normals(u)
    corners = [start + side, end + side, end - side, start - side, start - side]  # padded to 5
    rectangles = np.stack(corners, axis=1)
    collinear = step[:-1, 0] * step[1:, 1] - step[:-1, 1] * step[1:, 0] == 0
    mitres = _mitre_pieces(end[:-1], u[:-1], u[1:], collinear, radius, mitre_limit)
    return np.concatenate([rectangles, mitres])


def convex_pieces_meet(a: FloatArray, b: FloatArray) -> BoolArray:
    """(N,) whether convex polygon a[i] (N, V, 2) meets b[i] (N, W, 2), boundaries included.

    Separating-axis theorem: two convex polygons are disjoint iff their projections on the
    normal of some edge of one of them do not overlap. A repeated vertex makes a zero edge,
    whose axis separates nothing.
    """
    edges = np.concatenate([np.roll(a, -1, axis=1) - a, np.roll(b, -1, axis=1) - b], axis=1)
    axes = np.stack([-edges[..., 1], edges[..., 0]], axis=-1)  # (N, V + W, 2)
    proj_a = np.einsum("nkd,nvd->nkv", axes, a)
    proj_b = np.einsum("nkd,nvd->nkv", axes, b)
    apart = (proj_a.max(axis=2) < proj_b.min(axis=2)) | (proj_b.max(axis=2) < proj_a.min(axis=2))
    return ~apart.any(axis=1)


def pieces_meet(a: FloatArray, b: FloatArray) -> bool:
    """Whether the unions of convex pieces ``a`` (Ka, V, 2) and ``b`` (Kb, W, 2) meet."""
    if len(a) == 0 or len(b) == 0:
        return False
    lo_a, hi_a, lo_b, hi_b = a.min(axis=1), a.max(axis=1), b.min(axis=1), b.max(axis=1)
    boxes_overlap = ((lo_a[:, None] <= hi_b[None]) & (lo_b[None] <= hi_a[:, None])).all(axis=-1)
    ia, ib = np.nonzero(boxes_overlap)
    gap = np.sum((a[ia].mean(axis=1) - b[ib].mean(axis=1)) ** 2, axis=1)
    order = np.argsort(gap, kind="stable")
    for chunk in (order[:_NEAREST_FIRST], order[_NEAREST_FIRST:]):
        if chunk.size and convex_pieces_meet(a[ia[chunk]], b[ib[chunk]]).any():
            return True
    return False


def buffers_meet(
    line_a: NDArray,
    line_b: NDArray,
    radius: float = MAPTR_BUFFER_RADIUS_M,
    mitre_limit: float = MAPTR_MITRE_LIMIT,
) -> bool:
    """Whether the radius-``radius`` flat-capped, mitre-joined buffers of two (P, 2) polylines
    intersect (shapely: ``LineString(a).buffer(r, cap_style="flat", join_style="mitre")
    .intersects(...)``)."""
    pieces_a = buffer_pieces(line_a, radius, mitre_limit)
    return pieces_meet(pieces_a, buffer_pieces(line_b, radius, mitre_limit))


def buffers_meet_matrix(
    lines_a: NDArray,
    lines_b: NDArray,
    pairs: NDArray,
    radius: float = MAPTR_BUFFER_RADIUS_M,
    mitre_limit: float = MAPTR_MITRE_LIMIT,
) -> BoolArray:
    """(A, B) whether the buffers of lines_a[i] (A, n, 2) and lines_b[j] (B, m, 2) meet, for
    the pairs where ``pairs`` (A, B) is True; False elsewhere (not tested)."""
    wanted = np.asarray(pairs, dtype=bool)
    out = np.zeros(wanted.shape, dtype=bool)
    ia, ib = np.nonzero(wanted)
    pieces_a = {i: buffer_pieces(lines_a[i], radius, mitre_limit) for i in np.unique(ia)}
    pieces_b = {j: buffer_pieces(lines_b[j], radius, mitre_limit) for j in np.unique(ib)}
    for i, j in zip(ia, ib):
        out[i, j] = pieces_meet(pieces_a[i], pieces_b[j])
    return out
