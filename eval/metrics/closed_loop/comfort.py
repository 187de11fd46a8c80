"""Comfort, after nuPlan's ``ego_is_comfortable``: every signal within nuPlan's bounds.

nuPlan's published bounds (its ``ego_*_statistics`` configs), used here as they are:

- longitudinal acceleration in [-4.05, 2.40] m/s^2;
- |lateral acceleration| below 4.89 m/s^2;
- |yaw rate| below 0.95 rad/s;
- |yaw acceleration| below 1.93 rad/s^2;
- |longitudinal jerk| below 4.13 m/s^3;
- |jerk| (magnitude of the jerk vector) below 8.37 m/s^3.

The signals are derived from the ego's pose and speed at 10 Hz with Savitzky-Golay
derivatives (window 5, polynomial order 2: nuPlan's ``approximate_derivatives`` default):
acceleration and jerk vectors from the velocity vector, then projected on the heading;
yaw rate and yaw acceleration from the unwrapped heading. Episodes shorter than the window
use central differences. Binary, weight 2 in the score.
"""

from __future__ import annotations

import numpy as np
from scipy.signal import savgol_filter

MIN_LON_ACCEL = -4.05  # m/s^2
MAX_LON_ACCEL = 2.40  # m/s^2
MAX_ABS_LAT_ACCEL = 4.89  # m/s^2
MAX_ABS_YAW_RATE = 0.95  # rad/s
MAX_ABS_YAW_ACCEL = 1.93  # rad/s^2
MAX_ABS_LON_JERK = 4.13  # m/s^3
MAX_ABS_MAG_JERK = 8.37  # m/s^3
WINDOW, POLY_ORDER = 5, 2


def _derivative(y: np.ndarray, dt: float, order: int = 1) -> np.ndarray:
    y = np.asarray(y, np.float64)
    if len(y) >= WINDOW:
        return savgol_filter(y, WINDOW, POLY_ORDER, deriv=order, delta=dt, axis=0)
    out = y
    for _ in range(order):
        out = np.gradient(out, dt, axis=0) if len(out) > 1 else np.zeros_like(out)
    return out


def comfort_signals(heading: np.ndarray, speed: np.ndarray, dt: float = 0.1) -> dict[str, np.ndarray]:
    """(T,) time series: lon_accel, lat_accel, yaw_rate, yaw_accel, lon_jerk, jerk."""
    heading = np.unwrap(np.asarray(heading, np.float64))
    speed = np.asarray(speed, np.float64)
    f = np.stack([np.cos(heading), np.sin(heading)], -1)
    s = np.stack([-np.sin(heading), np.cos(heading)], -1)
    accel = _derivative(speed[:, None] * f, dt)
    lon = (accel * f).sum(-1)
    return {
        "lon_accel": lon,
        "lat_accel": (accel * s).sum(-1),
        "yaw_rate": _derivative(heading, dt),
        "yaw_accel": _derivative(heading, dt, 2),
        "lon_jerk": _derivative(lon, dt),
        "jerk": np.linalg.norm(_derivative(speed[:, None] * f, dt, 2), axis=-1),
    }


def comfort_violations(heading: np.ndarray, speed: np.ndarray, dt: float = 0.1) -> dict[str, bool]:
    """Which of nuPlan's six bounds the episode breaks."""
    if len(speed) < 2:
        return {k: False for k in ("lon_accel", "lat_accel", "yaw_rate", "yaw_accel", "lon_jerk", "jerk")}
    sig = comfort_signals(heading, speed, dt)
    return {
        "lon_accel": bool(sig["lon_accel"].min() < MIN_LON_ACCEL or sig["lon_accel"].max() > MAX_LON_ACCEL),
        "lat_accel": bool(np.abs(sig["lat_accel"]).max() >= MAX_ABS_LAT_ACCEL),
        "yaw_rate": bool(np.abs(sig["yaw_rate"]).max() >= MAX_ABS_YAW_RATE),
        "yaw_accel": bool(np.abs(sig["yaw_accel"]).max() >= MAX_ABS_YAW_ACCEL),
        "lon_jerk": bool(np.abs(sig["lon_jerk"]).max() >= MAX_ABS_LON_JERK),
        "jerk": bool(np.abs(sig["jerk"]).max() >= MAX_ABS_MAG_JERK),
    }


def is_comfortable(heading: np.ndarray, speed: np.ndarray, dt: float = 0.1) -> float:
    """1.0 if no bound is broken, else 0.0."""
    return float(not any(comfort_violations(heading, speed, dt).values()))
