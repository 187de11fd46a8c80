"""What a tracker fed by the cameras would have: only visible vehicles, optionally noisy.

With ``tracks="visible"`` the agent histories are cut from *observed* states instead of the
true ones: a vehicle is kept at a step only if at least ``visible_pixels`` of its pixels are
left visible (not hidden by nearer vehicles, not outside every view) in some camera, and its
position and heading get Gaussian detection noise (``detection_sigma`` metres per axis,
``detection_heading_sigma`` radians), drawn once per step from the episode's seed, so a past
detection keeps its error as the history slides. The ego is always kept, without noise.
``info["world_state"]`` and the forecasting scorer keep the true states and futures.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from .world import WorldState

TRACK_MODES = ("gt", "visible")


def observed_state(state: WorldState, visible: np.ndarray, sigma_xy: float, sigma_heading: float,
                   rng: np.random.Generator) -> WorldState:
    """The state with only the ego and the ``visible`` (V,) rows, noise added to the others."""
    keep = np.asarray(visible, bool).copy()
    keep[0] = True
    n = int(keep.sum())
    noise_xy = rng.normal(0.0, 1.0, (n, 2)) * sigma_xy
    noise_heading = rng.normal(0.0, 1.0, n) * sigma_heading
    noise_xy[0], noise_heading[0] = 0.0, 0.0
    per_vehicle = {name: getattr(state, name)[keep] for name in state.vehicle_fields()}
    per_vehicle["xy"] = per_vehicle["xy"] + noise_xy
    per_vehicle["heading"] = per_vehicle["heading"] + noise_heading
    return replace(state, **per_vehicle)


def visible_vehicles(pixel_counts: np.ndarray, num_vehicles: int, threshold: int) -> np.ndarray:
    """(V,) bool from the renderer's (K, boxes) visible-pixel counts, whose first V - 1 boxes
    are the vehicles after the ego (the ego itself: True)."""
    best = pixel_counts.max(axis=0)[: num_vehicles - 1] if pixel_counts.size else np.zeros(num_vehicles - 1, int)
    return np.r_[True, best >= threshold]
