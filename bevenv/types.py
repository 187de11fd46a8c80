"""Core data containers shared by every part of bevenv.

All arrays are numpy, float32 unless stated, in the ego frame (x right, y forward, z up,
metres; see ``bevenv.frames``). Containers are frozen dataclasses: build a new one instead
of mutating.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, fields

import numpy as np

HISTORY_STEPS = 20  # 2 s at 10 Hz; the last step is "now"
FUTURE_STEPS = 30  # 3 s at 10 Hz
NUM_MODES = 6
MAP_POINTS = 20  # MapTR's fixed vertex count per map element
STEP_SECONDS = 0.1  # 10 Hz everywhere


class ArrayFields:
    """Equality for containers of arrays: same type and every field equal, array by array.

    (The dataclass default compares fields as a tuple, which is ambiguous for arrays, so
    Gymnasium's checker could not compare two ``info`` dicts holding a Forecast.)
    """

    def __eq__(self, other):
        if type(other) is not type(self):
            return NotImplemented
        return all(_field_equal(getattr(self, f.name), getattr(other, f.name)) for f in fields(self))

    __hash__ = object.__hash__


def _field_equal(a, b) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return a is not None and b is not None and np.array_equal(a, b)
    return a == b


class MapClass(enum.IntEnum):
    """Vector map element classes (MapTR's three plus centerlines)."""

    DIVIDER = 0
    BOUNDARY = 1
    PED_CROSSING = 2
    CENTERLINE = 3


@dataclass(frozen=True, eq=False)
class AgentHistory(ArrayFields):
    """Past states of N agents over HISTORY_STEPS steps. Row 0 is the ego.

    heading is the yaw of each agent's forward axis in the ego frame, counter-clockwise
    from +x, so the ego's own heading "now" is pi/2.
    """

    track_ids: np.ndarray  # (N,) int64, -1 for padding rows
    xy: np.ndarray  # (N, T, 2)
    heading: np.ndarray  # (N, T)
    velocity: np.ndarray  # (N, T, 2)
    size: np.ndarray  # (N, 2) length, width
    valid: np.ndarray  # (N, T) bool

    @property
    def num_agents(self) -> int:
        return int(self.track_ids.shape[0])

    @property
    def present(self) -> np.ndarray:
        """(N,) bool: the agent is observed now (last history step)."""
        return self.valid[:, -1]


@dataclass(frozen=True, eq=False)
class VectorMap(ArrayFields):
    """M map elements, each a polyline of MAP_POINTS vertices.

    Ped crossings are closed polygons whose first and last vertex coincide.
    """

    points: np.ndarray  # (M, P, 2)
    classes: np.ndarray  # (M,) int64, MapClass values
    instance_ids: np.ndarray  # (M,) int64, stable over an episode (-1 when unknown)
    scores: np.ndarray | None = None  # (M,) detection confidence, for predicted maps
    laplace_scale: np.ndarray | None = None  # (M, P, 2) per-vertex uncertainty

    @property
    def num_elements(self) -> int:
        return int(self.points.shape[0])

    def of_class(self, cls: MapClass) -> np.ndarray:
        """The (m, P, 2) points of one class."""
        return self.points[self.classes == int(cls)]

    @staticmethod
    def empty(num_points: int = MAP_POINTS) -> "VectorMap":
        return VectorMap(
            points=np.zeros((0, num_points, 2), np.float32),
            classes=np.zeros((0,), np.int64),
            instance_ids=np.zeros((0,), np.int64),
        )


@dataclass(frozen=True, eq=False)
class CameraFrame(ArrayFields):
    """K synchronised pinhole camera images with their calibration.

    Camera axes follow OpenCV (x right, y down, z forward); cam_to_ego maps camera
    coordinates to the ego frame.
    """

    images: np.ndarray  # (K, H, W, 3) uint8 RGB
    intrinsics: np.ndarray  # (K, 3, 3)
    cam_to_ego: np.ndarray  # (K, 4, 4)
    names: tuple[str, ...]
    depth: np.ndarray | None = None  # (K, H, W) z-depth in metres, 0 where there is sky


@dataclass(frozen=True, eq=False)
class Forecast(ArrayFields):
    """Multimodal future trajectories for N agents, in the ego frame at prediction time."""

    track_ids: np.ndarray  # (N,) int64
    trajectories: np.ndarray  # (N, K, FUTURE_STEPS, 2)
    probabilities: np.ndarray  # (N, K), each row sums to 1


@dataclass(frozen=True)
class EgoPose:
    """The ego's pose in highway-env's world frame (x, y in metres, heading in radians)."""

    x: float
    y: float
    heading: float

    def as_array(self) -> np.ndarray:
        return np.array([self.x, self.y, self.heading], np.float64)
