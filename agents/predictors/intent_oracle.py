"""``intent_oracle``: lane following told what every driver's lamps show (privileged).

It reads the ground-truth lamps of each target now (``PredictionInputs.signals`` and
``braking``, from the world state: exactly what the cameras show, never-signalling and late
drivers included; never the future) and runs lane following on the given map. Then:

- **Branch** (turn indicators): for a target signalling left or right it promotes, among
  the modes lane following gives any probability, the one that ends furthest to that side
  (measured across the target's heading), if it ends at least SIGNALLED_SHIFT metres
  further that way than lane following's own first choice: the branch into the signalled
  lane, junction arm or roundabout exit. That mode becomes the first, with
  PROMOTED_PROBABILITY; the others keep their order and share the rest.
- **Speed** (brake lights): the first mode is re-timed along its own path
  (:func:`retime`): a target whose brake lights are on slows at BRAKING_DECELERATION until
  it stands (a standing one, whose lights are on, stays); one whose lights are off holds
  its current speed (it is not braking: lane following's acceleration, fitted over the
  last second, keeps braking that has ended). It goes first with the first mode's
  probability; lane following's modes follow (the last one dropped), so the untimed
  branch stays among the six.

It measures what the cues can give a predictor that sees them through the cameras (a rule,
not a proven bound: on Town it is worse than lane following at K=1, docs/world.md), not a
predictor for deployment: it needs the simulator's ground truth.
"""

from __future__ import annotations

import numpy as np

from ...predictor import PredictionInputs, Predictor, register_predictor
from ...signals import LEFT, RIGHT
from ...types import FUTURE_STEPS, STEP_SECONDS, Forecast
from .kinematic import _clipped_ramp_integral, motion_state, target_rows
from .lane_following import LaneFollowingPredictor

SIGNALLED_SHIFT = 1.5  # m: how much further to the signalled side a branch must end
PROMOTED_PROBABILITY = 0.9
# m/s^2 while the brake lights are on (twice their threshold in bevenv.signals). Chosen, with
# "lights off: constant speed" (against lane following's fitted acceleration, clipped
# variants of it and -0.5 m/s^2), for K=1 on the training seeds 0-4 of Intersection among 1,
# 1.5, 2, 3, 4, 6 and 8 m/s^2 (1.5 and 2 within 0.5 % of each other); never on the test
# seeds the docs report. It is a rule, not a bound: on Town's training seeds 0-2 it is 11.5 %
# worse at K=1 than lane following (Town's drivers speed up out of junctions, lights dark).
BRAKING_DECELERATION = 2.0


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


def cue_distances(speed: np.ndarray, braking: np.ndarray, lag: np.ndarray) -> np.ndarray:
    """(n, FUTURE_STEPS) metres travelled by each future step as the brake lights say: slowing
    at BRAKING_DECELERATION to a stop where they are on, at constant speed where off."""
    accel = np.where(braking, -BRAKING_DECELERATION, 0.0)[:, None]
    t = (np.asarray(lag)[:, None] + np.arange(1, FUTURE_STEPS + 1)[None]) * STEP_SECONDS
    return _clipped_ramp_integral(np.asarray(speed, np.float64)[:, None], accel, np.zeros_like(t), t)


def retime(path: np.ndarray, start: np.ndarray, yaw: float, distances: np.ndarray) -> np.ndarray:
    """(T, 2) the points ``distances`` metres along the polyline from ``start`` through
    ``path`` (a mode's (T, 2) positions), straight on past its end (along its last segment,
    or along ``yaw`` if it never leaves the start)."""
    points = np.vstack([start, path])
    step = np.sqrt((np.diff(points, axis=0) ** 2).sum(-1))
    moved = np.flatnonzero(step > 1e-9)
    if len(moved) == 0:
        return start + distances[:, None] * np.array([np.cos(yaw), np.sin(yaw)])
    points = points[np.r_[0, moved + 1]]
    arc = np.r_[0.0, np.cumsum(step[moved])]
    ahead = (points[-1] - points[-2]) / step[moved[-1]]
    beyond = np.maximum(distances - arc[-1], 0.0)
    inside = np.minimum(distances, arc[-1])
    along = np.stack([np.interp(inside, arc, points[:, 0]), np.interp(inside, arc, points[:, 1])], axis=-1)
    return along + beyond[:, None] * ahead


def first_mode_retimed(forecast: Forecast, start: np.ndarray, yaw: np.ndarray, distances: np.ndarray) -> Forecast:
    """Each target's first mode re-timed to ``distances`` (n, T) goes first, with the first
    mode's probability; the original modes follow, the last dropped, sharing the rest."""
    traj, prob = forecast.trajectories.astype(np.float64), forecast.probabilities.astype(np.float64)
    timed = np.stack([retime(traj[i, 0], start[i], yaw[i], distances[i]) for i in range(len(traj))]).reshape(traj[:, 0].shape)
    rest = prob[:, :-1]
    total = rest.sum(axis=1, keepdims=True)
    share = np.where(total > 0, rest / np.where(total > 0, total, 1.0), 1.0 / rest.shape[1])
    first = prob[:, :1]
    return Forecast(forecast.track_ids, np.concatenate([timed[:, None], traj[:, :-1]], axis=1),
                    np.concatenate([first, (1.0 - first) * share], axis=1))


@register_predictor("intent_oracle")
class IntentOraclePredictor(Predictor):
    """Lane following with each driver's signalled branch first, timed by its brake lights (privileged)."""

    name = "intent_oracle"
    requires = frozenset({"history", "vector_map", "signals"})

    def __init__(self):
        self._lanes = LaneFollowingPredictor()

    def predict(self, inputs: PredictionInputs) -> Forecast:
        forecast = self._lanes.predict(inputs)
        if len(inputs.target_ids) == 0:
            return forecast
        rows = target_rows(inputs.history, inputs.target_ids)
        state = motion_state(inputs.history, rows)
        branched = promote_signalled(forecast, inputs.signals[rows], state.xy, state.yaw)
        return first_mode_retimed(branched, state.xy, state.yaw, cue_distances(state.speed, inputs.braking[rows], state.lag))
