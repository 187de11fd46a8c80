"""Training-free kinematic predictors: constant velocity and CTRA, multimodal by spread.

Both read the targets' motion state from the history (:func:`motion_state`), then roll a
kinematic model forward for FUTURE_STEPS steps at 10 Hz (:func:`rollout`), one rollout per
mode. The K modes are not copies of one guess: each mode changes the estimated speed, yaw
rate or acceleration by a documented amount (``CV_MODES``, ``CTRA_MODES``), and the
nominal mode (no change) carries the most probability. Everything is vectorised over
agents and modes; there is no per-agent Python loop.

Frames: all inputs and outputs are in the ego frame at prediction time (x right, y
forward, yaw counter-clockwise from +x), as in :mod:`bevenv.frames`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...frames import wrap_angle
from ...predictor import PredictionInputs, Predictor, register_predictor
from ...types import FUTURE_STEPS, NUM_MODES, STEP_SECONDS, AgentHistory, Forecast

# ---------------------------------------------------------------------- constants
ESTIMATION_WINDOW = 11  # history points (1 s of differences) for yaw rate and acceleration
MAX_YAW_RATE = 1.0  # rad/s: |estimated yaw rate| is clipped to this
ACCEL_RANGE = (-5.0, 3.0)  # m/s^2: estimated acceleration is clipped to this
SUBSTEPS = 4  # integration sub-steps per 0.1 s step

# Constant velocity: (speed factor, yaw-rate offset rad/s, probability). Mode 0 is the
# pure constant-velocity line; the others cover slowing, speeding and gentle turns.
CV_MODES: tuple[tuple[float, float, float], ...] = (
    (1.00, 0.00, 0.40),
    (1.00, +0.15, 0.12),
    (1.00, -0.15, 0.12),
    (0.70, 0.00, 0.12),
    (1.30, 0.00, 0.12),
    (0.40, 0.00, 0.12),
)

# CTRA: (yaw-rate scale, yaw-rate offset rad/s, acceleration scale, acceleration offset
# m/s^2, probability), applied to the estimated (yaw rate, acceleration) as
# ``scale * estimate + offset``. Mode 0 is the plain CTRA rollout; mode 5 drops both
# estimates (a constant-velocity hedge for turns and accelerations that end).
CTRA_MODES: tuple[tuple[float, float, float, float, float], ...] = (
    (1.0, 0.00, 1.0, 0.0, 0.35),
    (1.0, +0.12, 1.0, 0.0, 0.13),
    (1.0, -0.12, 1.0, 0.0, 0.13),
    (1.0, 0.00, 1.0, +1.5, 0.13),
    (1.0, 0.00, 1.0, -2.0, 0.13),
    (0.0, 0.00, 0.0, 0.0, 0.13),
)


# ---------------------------------------------------------------------- motion state
@dataclass(frozen=True)
class MotionState:
    """Per-target state at its last valid history step (float64 arrays, shape (n,))."""

    xy: np.ndarray  # (n, 2) position
    yaw: np.ndarray  # heading, CCW from +x
    speed: np.ndarray  # >= 0, along the heading
    yaw_rate: np.ndarray  # rad/s, 0 when fewer than two valid steps
    accel: np.ndarray  # m/s^2, 0 when fewer than two valid steps
    lag: np.ndarray  # int: steps between the last valid step and "now" (0 = observed now)


def target_rows(history: AgentHistory, target_ids: np.ndarray) -> np.ndarray:
    """Row of each target in ``history``; ValueError names targets that are missing or never valid."""
    target_ids = np.asarray(target_ids, np.int64)
    ids = np.asarray(history.track_ids, np.int64)
    if len(ids) == 0:
        if len(target_ids):
            raise ValueError(f"targets {target_ids.tolist()} have no valid step in the history (it is empty)")
        return np.zeros(0, np.int64)
    order = np.argsort(ids, kind="stable")
    rows = order[np.minimum(np.searchsorted(ids[order], target_ids), len(ids) - 1)]
    found = (ids[rows] == target_ids) & np.asarray(history.valid, bool)[rows].any(axis=1)
    if not found.all():
        raise ValueError(f"targets {target_ids[~found].tolist()} have no valid step in the history")
    return rows


def _slope(y: np.ndarray, w: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Weighted least-squares slope of y(t) per row; 0 where fewer than two points."""
    nw = w.sum(axis=1)
    safe = np.maximum(nw, 1)
    tm = (w * t).sum(axis=1) / safe
    ym = (w * y).sum(axis=1) / safe
    dt = (t - tm[:, None]) * w
    den = (dt * (t - tm[:, None])).sum(axis=1)
    num = (dt * (y - ym[:, None])).sum(axis=1)
    return np.where((nw >= 2) & (den > 1e-12), num / np.where(den > 1e-12, den, 1.0), 0.0)


def motion_state(history: AgentHistory, rows: np.ndarray, window: int = ESTIMATION_WINDOW) -> MotionState:
    """Current state of the given history rows, with yaw rate and acceleration fitted over
    the last ``window`` contiguous valid steps (least squares; zero when unknown)."""
    valid = np.asarray(history.valid, bool)[rows]
    n, t = valid.shape
    xy = np.asarray(history.xy, np.float64)[rows]
    heading = np.asarray(history.heading, np.float64)[rows]
    vel = np.asarray(history.velocity, np.float64)[rows]
    idx = np.arange(t)
    last = t - 1 - np.argmax(valid[:, ::-1], axis=1)  # last valid step
    # Only the contiguous valid run that ends at the last valid step, within the window.
    gap_before = np.where(~valid & (idx[None] < last[:, None]), idx[None], -1).max(axis=1)
    use = (idx[None] > gap_before[:, None]) & (idx[None] <= last[:, None]) & (idx[None] > last[:, None] - window)
    r = np.arange(n)
    yaw = heading[r, last]
    direction = np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    speed_t = (vel * direction).sum(axis=-1)  # signed speed along the heading
    pair = use[:, 1:] & use[:, :-1]
    dh = np.where(pair, wrap_angle(np.diff(heading, axis=1)), 0.0)
    unwrapped = np.concatenate([np.zeros((n, 1)), np.cumsum(dh, axis=1)], axis=1)
    times = np.broadcast_to(idx * STEP_SECONDS, (n, t))
    w = use.astype(np.float64)
    yaw_rate = np.clip(_slope(unwrapped, w, times), -MAX_YAW_RATE, MAX_YAW_RATE)
    accel = np.clip(_slope(speed_t, w, times), *ACCEL_RANGE)
    return MotionState(
        xy=xy[r, last], yaw=yaw, speed=np.maximum(speed_t[r, last], 0.0),
        yaw_rate=yaw_rate, accel=accel, lag=(t - 1 - last).astype(np.int64),
    )


# ---------------------------------------------------------------------- rollout
def rollout(xy: np.ndarray, yaw: np.ndarray, speed: np.ndarray, yaw_rate: np.ndarray, accel: np.ndarray,
            lag: np.ndarray | None = None, steps: int = FUTURE_STEPS, dt: float = STEP_SECONDS,
            substeps: int = SUBSTEPS) -> np.ndarray:
    """Integrate constant yaw rate and acceleration (speed stops at 0) from each start.

    ``xy`` is (n, 2); yaw, speed, yaw_rate, accel broadcast to (n, k). Returns (n, k, steps, 2):
    positions at (lag + 1 .. lag + steps) * dt after the start. Each sub-step moves along
    the chord of its arc (exact for constant speed and yaw rate).
    """
    yaw, speed, yaw_rate, accel = np.broadcast_arrays(*(np.asarray(a, np.float64) for a in (yaw, speed, yaw_rate, accel)))
    speed = np.maximum(speed, 0.0)
    n, k = yaw.shape
    lag = np.zeros(n, np.int64) if lag is None else np.asarray(lag, np.int64)
    total = (int(lag.max()) if n else 0) + steps
    h = dt / substeps
    tm = (np.arange(total * substeps) + 0.5) * h  # sub-step midpoints
    # Exact distance over each sub-step, speed held at 0 once it gets there.
    dist = _clipped_ramp_integral(speed[..., None], accel[..., None], tm - h / 2, tm + h / 2)
    turn = yaw_rate[..., None] * h
    chord = dist * np.sinc(turn / (2 * np.pi))  # sin(turn/2)/(turn/2)
    yaw_mid = yaw[..., None] + yaw_rate[..., None] * tm
    disp = chord[..., None] * np.stack([np.cos(yaw_mid), np.sin(yaw_mid)], axis=-1)
    path = np.cumsum(disp, axis=2)  # (n, k, total*substeps, 2)
    pick = (lag[:, None] + np.arange(1, steps + 1)[None]) * substeps - 1  # (n, steps)
    out = np.take_along_axis(path, np.broadcast_to(pick[:, None, :, None], (n, k, steps, 1)), axis=2)
    return out + np.asarray(xy, np.float64)[:, None, None, :]


def _clipped_ramp_integral(v0: np.ndarray, a: np.ndarray, t0: np.ndarray, t1: np.ndarray) -> np.ndarray:
    """Integral over [t0, t1] of max(v0 + a t, 0), for v0 >= 0."""
    def cum(t):  # integral from 0 to t of max(v0 + a s, 0)
        stop = np.where(a < 0, v0 / np.where(a < 0, -a, 1.0), np.inf)
        tc = np.minimum(t, stop)
        return v0 * tc + 0.5 * a * tc * tc
    return cum(t1) - cum(t0)


def _forecast(target_ids: np.ndarray, trajectories: np.ndarray, probabilities: np.ndarray) -> Forecast:
    return Forecast(
        track_ids=np.asarray(target_ids, np.int64).copy(),
        trajectories=trajectories.astype(np.float32),
        probabilities=probabilities.astype(np.float32),
    )


def _empty_forecast(target_ids: np.ndarray) -> Forecast:
    n = len(target_ids)
    return _forecast(target_ids, np.zeros((n, NUM_MODES, FUTURE_STEPS, 2)), np.zeros((n, NUM_MODES)))


# ---------------------------------------------------------------------- predictors
def constant_velocity_modes(state: MotionState) -> tuple[np.ndarray, np.ndarray]:
    """(n, K, T, 2) trajectories and (n, K) probabilities of the constant-velocity spread."""
    modes = np.asarray(CV_MODES, np.float64)
    factor, yaw_off, prob = modes[:, 0], modes[:, 1], modes[:, 2]
    n = len(state.yaw)
    traj = rollout(state.xy, state.yaw[:, None], state.speed[:, None] * factor[None], yaw_off[None], 0.0, state.lag)
    return traj, np.broadcast_to(prob / prob.sum(), (n, len(prob))).copy()


@register_predictor("constant_velocity")
class ConstantVelocityPredictor(Predictor):
    """Constant speed and heading, spread over K modes by speed factors and yaw-rate offsets.

    Mode 0 is the exact constant-velocity line; ``CV_MODES`` lists the spread.
    """

    name = "constant_velocity"
    requires = frozenset({"history"})

    def predict(self, inputs: PredictionInputs) -> Forecast:
        if len(inputs.target_ids) == 0:
            return _empty_forecast(inputs.target_ids)
        state = motion_state(inputs.history, target_rows(inputs.history, inputs.target_ids))
        traj, prob = constant_velocity_modes(state)
        return _forecast(inputs.target_ids, traj, prob)


@register_predictor("ctra")
class CTRAPredictor(Predictor):
    """Constant turn rate and acceleration, fitted over the last second of history.

    Spread over K modes by yaw-rate and acceleration changes (``CTRA_MODES``).
    """

    name = "ctra"
    requires = frozenset({"history"})

    def predict(self, inputs: PredictionInputs) -> Forecast:
        if len(inputs.target_ids) == 0:
            return _empty_forecast(inputs.target_ids)
        s = motion_state(inputs.history, target_rows(inputs.history, inputs.target_ids))
        m = np.asarray(CTRA_MODES, np.float64)
        yaw_rate = m[None, :, 0] * s.yaw_rate[:, None] + m[None, :, 1]
        accel = m[None, :, 2] * s.accel[:, None] + m[None, :, 3]
        traj = rollout(s.xy, s.yaw[:, None], s.speed[:, None], yaw_rate, accel, s.lag)
        prob = np.broadcast_to(m[:, 4] / m[:, 4].sum(), yaw_rate.shape).copy()
        return _forecast(inputs.target_ids, traj, prob)
