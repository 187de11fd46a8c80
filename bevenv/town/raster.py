"""World-aligned rasters of lane surfaces, for the map checks and for painting curbs."""

from __future__ import annotations

import cv2
import numpy as np
from highway_env.road.lane import AbstractLane

from .lanes import sample_lane_points


def lane_outline(lane: AbstractLane, spacing: float = 1.0) -> np.ndarray:
    """The lane's surface as a closed polygon (left side forwards, right side back)."""
    left, right = sample_lane_points(lane, spacing, (-lane.width / 2, lane.width / 2))
    return np.concatenate([left, right[::-1]])


class Raster:
    """A grid over the given polygons plus ``margin`` (row along world y)."""

    def __init__(self, polygons: list[np.ndarray], resolution: float, margin: float = 5.0):
        corners = np.concatenate(polygons)
        self.resolution = resolution
        self.origin = corners.min(0) - margin
        size = np.ceil((corners.max(0) + margin - self.origin) / resolution).astype(int)
        self.shape = (int(size[1]), int(size[0]))

    def pixels(self, xy: np.ndarray) -> np.ndarray:
        px = np.floor((np.asarray(xy) - self.origin) / self.resolution).astype(int)
        return np.clip(px, 0, [self.shape[1] - 1, self.shape[0] - 1])

    def lookup(self, image: np.ndarray, xy: np.ndarray) -> np.ndarray:
        px = self.pixels(xy)
        return image[px[..., 1], px[..., 0]]

    def world(self, col: int, row: int) -> np.ndarray:
        return self.origin + (np.array([col, row]) + 0.5) * self.resolution

    def fill(self, polygons: list[np.ndarray]) -> np.ndarray:
        """The union of the polygons. One fillPoly call per polygon: given several at once,
        cv2 fills by crossing parity and leaves holes where polygons overlap."""
        mask = np.zeros(self.shape, np.uint8)
        shift = 3
        for p in polygons:
            px = np.rint(((p - self.origin) / self.resolution - 0.5) * (1 << shift)).astype(np.int32)
            cv2.fillPoly(mask, [px], 1, cv2.LINE_8, shift)
        return mask
