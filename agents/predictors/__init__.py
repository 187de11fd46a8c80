"""Predictors that need no training; importing this package registers them by name.

- ``constant_velocity``: :class:`ConstantVelocityPredictor`
- ``ctra``: :class:`CTRAPredictor` (constant turn rate and acceleration)
- ``lane_following``: :class:`LaneFollowingPredictor` (rides the given map's centerlines)
"""

from .kinematic import ConstantVelocityPredictor, CTRAPredictor
from .lane_following import LaneFollowingPredictor

__all__ = ["ConstantVelocityPredictor", "CTRAPredictor", "LaneFollowingPredictor"]
