"""Vehicle categories: cars, vans, trucks and buses, with their sizes.

With ``vehicle_mix="mixed"`` every vehicle but the ego draws a category when it is first
seen (from the episode's seed and its track id, so in every process the same), then a
length, width and height uniformly within the category's ranges. The length and width
become the highway-env vehicle's own (its collisions and IDM gaps use them); a long
category that would overlap a neighbour on its lane is drawn as a car instead. With
``"cars"`` (the default, so that the stock scenarios' numbers stay comparable) every vehicle
keeps highway-env's 5 x 2 m and bevenv's 1.5 m height.

Codes (int8), in ``info["world_state"]["category"]``, ``obs["agents"]["category"]`` and
datasets:

| value | category | length m | width m | height m | share in "mixed" |
|---|---|---|---|---|---|
| 0 | car | 4.2-5.0 | 1.8-2.0 | 1.4-1.6 | 0.75 |
| 1 | van | 5.0-6.0 | 2.0-2.2 | 1.9-2.6 | 0.12 |
| 2 | truck | 7.5-10.0 | 2.4-2.5 | 3.0-3.5 | 0.08 |
| 3 | bus | 10.0-12.0 | 2.5-2.55 | 3.0-3.3 | 0.05 |
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CAR, VAN, TRUCK, BUS = 0, 1, 2, 3
MIXES = ("cars", "mixed")
DEFAULT_HEIGHT = 1.5  # m: highway-env's vehicles have no height
CLEARANCE = 1.0  # m left between a resized vehicle and its neighbours on the lane


@dataclass(frozen=True)
class Category:
    name: str
    length: tuple[float, float]
    width: tuple[float, float]
    height: tuple[float, float]
    share: float


CATEGORIES = (
    Category("car", (4.2, 5.0), (1.8, 2.0), (1.4, 1.6), 0.75),
    Category("van", (5.0, 6.0), (2.0, 2.2), (1.9, 2.6), 0.12),
    Category("truck", (7.5, 10.0), (2.4, 2.5), (3.0, 3.5), 0.08),
    Category("bus", (10.0, 12.0), (2.5, 2.55), (3.0, 3.3), 0.05),
)


def _size(rng: np.random.Generator, category: int) -> np.ndarray:
    c = CATEGORIES[category]
    return np.array([rng.uniform(*c.length), rng.uniform(*c.width), rng.uniform(*c.height)])


def draw(seed: int, track_id: int) -> tuple[int, np.ndarray]:
    """(category, (length, width, height)) of one track."""
    rng = np.random.default_rng([int(seed), int(track_id), 7])
    k = int(rng.choice(len(CATEGORIES), p=[c.share for c in CATEGORIES]))
    return k, _size(rng, k)


def fits(vehicle, length: float, others: list) -> bool:
    """Whether the vehicle, ``length`` long, keeps CLEARANCE to every other vehicle on its lane."""
    lane = vehicle.road.network.get_lane(vehicle.lane_index)
    s = lane.local_coordinates(vehicle.position)[0]
    for other in others:
        if other is vehicle or other.lane_index != vehicle.lane_index:
            continue
        gap = abs(lane.local_coordinates(other.position)[0] - s) - (length + other.LENGTH) / 2
        if gap < CLEARANCE:
            return False
    return True


class VehicleTypes:
    """Categories and heights per track over an episode; resizes vehicles when first seen."""

    def __init__(self, mix: str):
        if mix not in MIXES:
            raise ValueError(f"vehicle_mix must be one of {list(MIXES)}, got {mix!r}")
        self.mix = mix
        self._seed = 0
        self._known: dict[int, tuple[int, float]] = {}

    def reset(self, seed: int) -> None:
        self._seed = int(seed)
        self._known = {}

    def update(self, vehicles: list, track_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(V,) int8 categories and (V,) heights; vehicles seen for the first time (the ego,
        track 0, excepted) get their category's size."""
        for v, tid in zip(vehicles, track_ids):
            tid = int(tid)
            if tid in self._known:
                continue
            category, size = (CAR, None) if self.mix == "cars" or tid == 0 else draw(self._seed, tid)
            if size is not None and category != CAR and not fits(v, size[0], vehicles):
                category, size = CAR, _size(np.random.default_rng([self._seed, tid, 8]), CAR)  # a car where it did not fit
            if size is None:
                self._known[tid] = (CAR, DEFAULT_HEIGHT)
                continue
            v.LENGTH, v.WIDTH = float(size[0]), float(size[1])
            v.diagonal = float(np.hypot(v.LENGTH, v.WIDTH))  # highway-env's collision pre-check
            self._known[tid] = (category, float(size[2]))
        known = [self._known[int(t)] for t in track_ids]
        return np.array([k for k, _ in known], np.int8), np.array([h for _, h in known], np.float64)
