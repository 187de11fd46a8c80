"""The road surface as a planner reads it from the observation's map: how far points are off it.

nuPlan's drivable-area metric measures each corner of the ego's box against the map's
drivable surface; bevenv's (``EgoTracer._corner_off_road``) against the union of the lane
surfaces. The observation's vector map (``obs["map"]``) carries that surface's outline: its
``BOUNDARY`` elements are the contour of the same union (:mod:`bevenv.gt_map`), clipped to the
perception range and resampled to 20 vertices each. :class:`RoadOutline` reads them as segments.

A point's side of the outline is the parity of the outline's crossings on the segment from an
anchor known to lie on the road (a point of the route's centerline) to the point: an odd count
puts it off the road, at its distance from the nearest outline segment. The outline is whole
only inside the perception range, so a point is judged only where that segment lies inside the
range the map covers (the box spanned by the map's points, which are clipped to it); elsewhere
the outline knows nothing and says so (``known``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...types import MapClass


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


@dataclass(frozen=True)
class RoadOutline:
    """The drivable surface's outline in the ego frame: segments ``start`` -> ``end`` (S, 2),
    known inside the axis-aligned box ``lo`` .. ``hi`` (2,)."""

    start: np.ndarray
    end: np.ndarray
    lo: np.ndarray
    hi: np.ndarray

    @classmethod
    def from_observation(cls, observation: dict) -> "RoadOutline | None":
        """The outline of ``obs["map"]``; None without a map or without a boundary in it (a
        map that shows no road edge cannot place one)."""
        m = observation.get("map")
        if m is None:
            return None
        keep = np.asarray(m["mask"], bool)
        points = np.asarray(m["points"], np.float64)[keep]
        boundary = points[np.asarray(m["classes"])[keep] == int(MapClass.BOUNDARY)]
        if len(boundary) == 0:
            return None
        flat = points.reshape(-1, 2)
        return cls(boundary[:, :-1].reshape(-1, 2), boundary[:, 1:].reshape(-1, 2), flat.min(axis=0), flat.max(axis=0))

    def covers(self, xy: np.ndarray) -> np.ndarray:
        """(...) whether points (..., 2) lie inside the range the map covers."""
        return ((xy >= self.lo) & (xy <= self.hi)).all(axis=-1)

    def off_road(self, xy: np.ndarray, anchor: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(distance off the road (m), known) of points ``xy`` (..., 2), each judged from its
        ``anchor`` (..., 2), a point on the road: 0 on the road; where not ``known`` (the point
        or its anchor outside the map's range) 0 too."""
        q = np.asarray(xy, np.float64).reshape(-1, 1, 2)
        a = np.broadcast_to(np.asarray(anchor, np.float64), np.shape(xy)).reshape(-1, 1, 2)
        s0, edge = self.start[None], (self.end - self.start)[None]
        d = q - a
        denom = _cross(d, edge)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = _cross(s0 - a, edge) / denom  # along anchor -> point
            u = _cross(s0 - a, d) / denom  # along the outline segment; [0, 1): a shared vertex counts once
        crossings = ((t >= 0) & (t <= 1) & (u >= 0) & (u < 1)).sum(axis=1)
        along = np.clip(((q - s0) * edge).sum(-1) / np.maximum((edge**2).sum(-1), 1e-12), 0.0, 1.0)
        gap = np.linalg.norm(s0 + along[..., None] * edge - q, axis=-1).min(axis=1)
        known = self.covers(q[:, 0]) & self.covers(a[:, 0])
        off = np.where(known & (crossings % 2 == 1), gap, 0.0)
        return off.reshape(np.shape(xy)[:-1]), known.reshape(np.shape(xy)[:-1])
