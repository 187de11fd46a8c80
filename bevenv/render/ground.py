"""The painted ground around the ego: a world-aligned top-down texture of road surface,
markings and crossings.

The ground is flat, so every camera sees it through a homography of this texture
(``bevenv.render.cameras``). The texture covers a square around the ego and is redrawn
only when the ego has moved ``refresh_distance`` from its centre, so a step costs nothing
here most of the time.
"""

from __future__ import annotations

import cv2
import numpy as np

from .. import polyline
from ..gt_map import RoadGeometry
from . import palette

# m: wider than real lines (0.10-0.15 m) so that they survive the 160 x 96 back camera (a
# 0.15 m edge line 20 m behind and 14 m aside fades into the asphalt at 480 x 270 already);
# the env's marking_width option sets it.
MARKING_WIDTH = 0.3
DASH_LENGTH, DASH_PERIOD = 3.0, 6.0  # m: dashed dividers
ZEBRA_BAR, ZEBRA_PERIOD = 0.5, 1.0  # m: crossing stripes across the road
_SHIFT = 3  # cv2 fixed-point bits for sub-pixel drawing


class _Strokes:
    """Polylines or polygons with bounding boxes, for cheap culling to a window."""

    def __init__(self, shapes: list[np.ndarray]):
        self.shapes = shapes
        self.boxes = (
            np.array([[s[:, 0].min(), s[:, 1].min(), s[:, 0].max(), s[:, 1].max()] for s in shapes])
            if shapes
            else np.zeros((0, 4))
        )

    def within(self, lo: np.ndarray, hi: np.ndarray) -> list[np.ndarray]:
        b = self.boxes
        hit = (b[:, 0] <= hi[0]) & (b[:, 2] >= lo[0]) & (b[:, 1] <= hi[1]) & (b[:, 3] >= lo[1])
        return [self.shapes[i] for i in np.flatnonzero(hit)]


def dashes(points: np.ndarray) -> list[np.ndarray]:
    dense = polyline.densify(points, 0.5)
    s = polyline.arc_length(dense)
    return [dense[a:b] for a, b in polyline.runs((s % DASH_PERIOD) < DASH_LENGTH) if b - a >= 2]


def _zebra_bars(crossing: np.ndarray) -> list[np.ndarray]:
    """Bars along the road direction, spaced across the road; crossing is (a-, b-, b+, a+)."""
    a0, b0, b1, a1 = crossing
    width = np.linalg.norm(b0 - a0)
    across = (b0 - a0) / max(width, 1e-9)
    bars = []
    for start in np.arange(0.25, width - ZEBRA_BAR / 2, ZEBRA_PERIOD):
        end = min(start + ZEBRA_BAR, width - 0.25)
        bars.append(np.array([a0 + start * across, a0 + end * across, a1 + end * across, a1 + start * across]))
    return bars


class GroundCanvas:
    def __init__(
        self,
        geometry: RoadGeometry,
        resolution: float = 0.1,
        half_size: float = 70.0,
        refresh_distance: float = 20.0,
        marking_width: float = MARKING_WIDTH,
    ):
        # A marking narrower than two texels at the default resolution gets finer texels.
        self.resolution = min(resolution, marking_width / 2) if marking_width < 2 * resolution else resolution
        self.marking_width = marking_width
        self.half_size = half_size
        self.refresh_distance = refresh_distance
        self._geometry = geometry
        solid = [c for m in geometry.markings if m.solid for c in _chunks(m.points)]
        self._solid = _Strokes(solid)
        self._dashed = _Strokes([d for m in geometry.markings if not m.solid for d in dashes(m.points)])
        self._zebra = _Strokes([bar for c in geometry.crossings for bar in _zebra_bars(c)])
        size = int(round(2 * half_size / resolution))
        self.image = np.empty((size, size, 3), np.uint8)
        self._grass = np.full_like(self.image, palette.GRASS)
        self._asphalt = np.full_like(self.image, palette.ASPHALT)
        self.origin: np.ndarray | None = None  # world xy of the top-left pixel centre

    def world_to_pixel(self) -> np.ndarray:
        """(3, 3) affine map from world (x, y, 1) to canvas pixel (u, v, 1)."""
        m = np.eye(3) / self.resolution
        m[2, 2] = 1.0
        m[:2, 2] = -self.origin / self.resolution
        return m

    def update(self, ego_xy: np.ndarray) -> bool:
        """Redraw when the ego nears the edge; returns whether it redrew."""
        ego_xy = np.asarray(ego_xy, np.float64)
        if self.origin is not None and np.abs(ego_xy - (self.origin + self.half_size)).max() < self.refresh_distance:
            return False
        self.origin = ego_xy - self.half_size
        self._draw()
        return True

    def _draw(self) -> None:
        lo, hi = self.origin, self.origin + 2 * self.half_size
        img = self.image
        # The road surface is the GT map's own drivable raster, so the images and the
        # map's boundaries can never disagree.
        np.copyto(img, self._grass)
        cv2.copyTo(self._asphalt, self._geometry.drivable_window(lo, img.shape[:2], self.resolution), img)
        to_px = lambda shapes: [np.rint((s - lo) / self.resolution * (1 << _SHIFT)).astype(np.int32) for s in shapes]
        cv2.fillPoly(img, to_px(self._zebra.within(lo, hi)), palette.PAINT, cv2.LINE_AA, _SHIFT)
        thickness = max(1, int(round(self.marking_width / self.resolution)))
        lines = self._solid.within(lo, hi) + self._dashed.within(lo, hi)
        cv2.polylines(img, to_px(lines), False, palette.PAINT, thickness, cv2.LINE_AA, _SHIFT)


def _chunks(points: np.ndarray, size: int = 32) -> list[np.ndarray]:
    return [points[a : a + size + 1] for a in range(0, len(points) - 1, size)]
