"""The built-in predictors; importing this package registers them by name.

- ``constant_velocity``: :class:`ConstantVelocityPredictor`
- ``ctra``: :class:`CTRAPredictor` (constant turn rate and acceleration)
- ``lane_following``: :class:`LaneFollowingPredictor` (rides the given map's centerlines)
- ``intent_oracle``: :class:`IntentOraclePredictor` (lane following told the true turn
  indicators: privileged, an upper bound on what the lamps can tell)
- ``hivt``: the trained HiVT-style predictor (:mod:`.hivt`), from a checkpoint
- ``densetnt``: the trained DenseTNT-style predictor (:mod:`.densetnt`), from a checkpoint
"""

from . import densetnt, hivt  # noqa: F401  (register "densetnt", "hivt"; torch is imported only when one is made)

from .kinematic import ConstantVelocityPredictor, CTRAPredictor
from .intent_oracle import IntentOraclePredictor
from .lane_following import LaneFollowingPredictor

__all__ = ["ConstantVelocityPredictor", "CTRAPredictor", "IntentOraclePredictor", "LaneFollowingPredictor"]
