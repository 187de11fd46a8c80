"""The arrays a closed-loop episode leaves behind, as the metrics read them.

:class:`EpisodeTrace` holds plain arrays only (no simulator objects): the ego's and every
other vehicle's pose, speed and size at each 10 Hz step, plus the per-step map lookups the
runner precomputes from the road network (lane membership, drivable-area distances, speed
limits, progress increments). Any 2-D frame works as long as a heading ``h`` points along
``(cos h, sin h)``; the runner fills it in highway-env's world frame.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

STEP_SECONDS = 0.1


@dataclass(frozen=True)
class EpisodeTrace:
    """T steps of one episode (step 0 is the reset), N other vehicles (padded over time)."""

    ego_xy: np.ndarray  # (T, 2)
    ego_heading: np.ndarray  # (T,)
    ego_speed: np.ndarray  # (T,) m/s along the heading
    ego_size: np.ndarray  # (2,) length, width
    others_xy: np.ndarray  # (T, N, 2)
    others_heading: np.ndarray  # (T, N)
    others_speed: np.ndarray  # (T, N)
    others_size: np.ndarray  # (N, 2)
    others_present: np.ndarray  # (T, N) bool
    others_kind: np.ndarray  # (N,) int: 0 vehicle, 1 static object
    ego_multi_lane: np.ndarray  # (T,) bool: the ego's box straddles a lane boundary
    ego_in_junction: np.ndarray  # (T,) bool: its centre lies on the surface (within width and ends) of lanes of two or more roads
    corner_off_road: np.ndarray  # (T, 4) m: distance of each box corner from the drivable area (0 on it)
    lane_id: np.ndarray  # (T,) int: the lane the ego is assigned to, -1 when none
    lane_s: np.ndarray  # (T,) m: the ego's arc length along that lane
    progress: np.ndarray  # (T,) m: progress along the lanes since the previous step (0 at step 0)
    speed_limit: np.ndarray  # (T,) m/s, NaN where unknown
    ego_crashed: np.ndarray | None = None  # (T,) bool: the simulator's crashed flag, when known
    others_crashed: np.ndarray | None = None  # (T, N) bool
    dt: float = STEP_SECONDS

    @property
    def num_steps(self) -> int:
        return int(self.ego_xy.shape[0])

    def as_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def save(self, path) -> None:
        np.savez_compressed(path, **{k: np.asarray(v) for k, v in self.as_dict().items() if v is not None})

    @classmethod
    def load(cls, path) -> "EpisodeTrace":
        with np.load(path) as data:
            values = {f.name: data[f.name] for f in fields(cls) if f.name in data.files}
        values["dt"] = float(values["dt"])
        return cls(**values)
