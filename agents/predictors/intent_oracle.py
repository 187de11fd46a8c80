"""``intent_oracle``: lane following told which way each driver signals (privileged).

It reads the ground-truth turn indicators (``PredictionInputs.signals``, from the world
state: exactly what the lamps show, never-signalling and late drivers included) and runs
lane following on the given map. For a target signalling left or right it promotes, among
the modes lane following gives any probability, the one that ends furthest to that side
(measured across the target's heading), if it ends at least SIGNALLED_SHIFT metres further
that way than lane following's own first choice: the branch into the signalled lane,
junction arm or roundabout exit. That mode becomes the first, with PROMOTED_PROBABILITY;
the others keep their order and share the rest. Targets not signalling, or whose first
choice already goes furthest that way, keep lane following's forecast.

It is an upper bound on what the cues can give a predictor that sees them through the
cameras, not a predictor for deployment: it needs the simulator's ground truth.
"""

from __future__ import annotations

import numpy as np

from ...predictor import PredictionInputs, Predictor, register_predictor
from ...signals import LEFT, RIGHT
from ...types import Forecast
from .kinematic import target_rows
from .lane_following import LaneFollowingPredictor

SIGNALLED_SHIFT = 1.5  # m: how much further to the signalled side a branch must end
PROMOTED_PROBABILITY = 0.9


def leftward_shift(trajectories: np.ndarray, xy: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(n, K) how far left of the target's heading line (through ``xy`` along ``yaw``, ego
    frame, counter-clockwise) each mode ends, in metres."""
    end = trajectories[:, :, -1] - xy[:, None]
    return np.cos(yaw)[:, None] * end[..., 1] - np.sin(yaw)[:, None] * end[..., 0]


def promote_signalled(forecast: Forecast, signal: np.ndarray, xy: np.ndarray, yaw: np.ndarray) -> Forecast:
    """The forecast with each signalling target's signalled branch put first."""
    traj, prob = forecast.trajectories.copy(), forecast.probabilities.copy()
    side = np.where(signal == LEFT, 1.0, np.where(signal == RIGHT, -1.0, 0.0))
    shift = leftward_shift(traj, xy, yaw) * side[:, None]  # towards the signalled side
    for i in np.flatnonzero(side != 0):
        order = np.argsort(-prob[i], kind="stable")
        # The branch furthest the signalled way among those lane following believes in at all
        # (probability > 0; its zero-probability fillers are spreads, not branches). The most
        # probable of those "further that way than the first choice" would pick, for a driver
        # signalling its roundabout exit, a ring continuation that merely curves less the
        # other way.
        candidates = [j for j in order if prob[i, j] > 0]
        best = max(candidates, key=lambda j: shift[i, j])
        if shift[i, best] - shift[i, order[0]] < SIGNALLED_SHIFT:
            continue
        rest = [j for j in order if j != best]
        others = prob[i, rest]
        share = others / others.sum() if others.sum() > 0 else np.full(len(rest), 1.0 / len(rest))
        traj[i] = np.concatenate([traj[i, [best]], traj[i, rest]])
        prob[i] = np.r_[PROMOTED_PROBABILITY, (1.0 - PROMOTED_PROBABILITY) * share]
    return Forecast(forecast.track_ids, traj, prob)


@register_predictor("intent_oracle")
class IntentOraclePredictor(Predictor):
    """Lane following that puts each signalling driver's signalled branch first (privileged)."""

    name = "intent_oracle"
    requires = frozenset({"history", "vector_map", "signals"})

    def __init__(self):
        self._lanes = LaneFollowingPredictor()

    def predict(self, inputs: PredictionInputs) -> Forecast:
        forecast = self._lanes.predict(inputs)
        if len(inputs.target_ids) == 0:
            return forecast
        rows = target_rows(inputs.history, inputs.target_ids)
        h = inputs.history
        return promote_signalled(forecast, inputs.signals[rows], h.xy[rows, -1].astype(np.float64), h.heading[rows, -1].astype(np.float64))
