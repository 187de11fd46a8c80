"""Comfort, as nuPlan's ``ego_is_comfortable`` computes it: six signals within strict bounds.

nuPlan's bounds (``ego_*_statistics`` configs of nuplan-devkit), each checked strictly
(``min < value < max`` for every sample, ``WithinBoundMetricBase._compute_within_bound``):

- longitudinal acceleration in (-4.05, 2.40) m/s^2;
- |lateral acceleration| < 4.89 m/s^2;
- |yaw rate| < 0.95 rad/s;
- |yaw acceleration| < 1.93 rad/s^2;
- |longitudinal jerk| < 4.13 m/s^3;
- |jerk| < 8.37 m/s^3, where jerk is the derivative of the acceleration *magnitude*.

The extractors (nuplan ``metrics/utils/state_extractors.py``), all Savitzky-Golay filters
over the 10 Hz ego states, windows cut to the episode's length:

- acceleration (lon, lat, magnitude): the ego state's acceleration smoothed with window 8,
  polynomial order 2 (``extract_ego_acceleration``);
- jerk: the first derivative of that smoothed acceleration, window 15, order 2
  (``extract_ego_jerk``); longitudinal jerk from the longitudinal component, jerk from the
  magnitude;
- yaw rate: first derivative of the unwrapped heading, window 5, order 2; yaw acceleration:
  its second derivative, window 5, order 3 (``extract_ego_yaw_rate`` passes no window, so
  ``approximate_derivatives``' default of 5 applies);
- every signal rounded to 8 decimals.

Departure (bevenv keeps poses and speeds, not nuPlan's dynamic car state): the ego state's
acceleration is rebuilt from them as the motion model applied it over the last step, the
backward difference of the speed (longitudinal) and speed times the backward-difference
yaw rate (lateral, the centripetal acceleration); the first step repeats the second's.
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

ACCEL_WINDOW, ACCEL_ORDER = 8, 2
JERK_WINDOW, JERK_ORDER = 15, 2
YAW_WINDOW, YAW_RATE_ORDER, YAW_ACCEL_ORDER = 5, 2, 3
DECIMALS = 8
SIGNALS = ("lon_accel", "lat_accel", "yaw_rate", "yaw_accel", "lon_jerk", "jerk")
# (low, high) per signal, both exclusive.
BOUNDS: dict[str, tuple[float, float]] = {
    "lon_accel": (MIN_LON_ACCEL, MAX_LON_ACCEL),
    "lat_accel": (-MAX_ABS_LAT_ACCEL, MAX_ABS_LAT_ACCEL),
    "yaw_rate": (-MAX_ABS_YAW_RATE, MAX_ABS_YAW_RATE),
    "yaw_accel": (-MAX_ABS_YAW_ACCEL, MAX_ABS_YAW_ACCEL),
    "lon_jerk": (-MAX_ABS_LON_JERK, MAX_ABS_LON_JERK),
    "jerk": (-MAX_ABS_MAG_JERK, MAX_ABS_MAG_JERK),
}


def savgol(y: np.ndarray, window: int, order: int, deriv: int = 0, dt: float = 1.0) -> np.ndarray:
    """nuPlan's Savitzky-Golay step along the last axis: the window cut to the series' length
    (and the order below the window, which nuPlan would reject, for series under four samples)."""
    y = np.asarray(y, np.float64)
    window = min(window, y.shape[-1])
    order = min(order, window - 1)
    if deriv > order:
        return np.zeros_like(y)
    return np.round(savgol_filter(y, window, order, deriv=deriv, delta=dt, axis=-1), DECIMALS)


def state_accelerations(heading: np.ndarray, speed: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(lon, lat) acceleration the ego state carries at each step (last axis): what moved it there."""
    heading = np.unwrap(np.asarray(heading, np.float64), axis=-1)
    speed = np.asarray(speed, np.float64)
    if speed.shape[-1] < 2:
        return np.zeros_like(speed), np.zeros_like(speed)
    lon = np.diff(speed, axis=-1) / dt
    lat = speed[..., 1:] * np.diff(heading, axis=-1) / dt
    return np.concatenate([lon[..., :1], lon], -1), np.concatenate([lat[..., :1], lat], -1)


def comfort_signals(heading: np.ndarray, speed: np.ndarray, dt: float = 0.1) -> dict[str, np.ndarray]:
    """Time series (along the last axis) of the six signals nuPlan bounds, named as :data:`SIGNALS`."""
    heading = np.unwrap(np.asarray(heading, np.float64), axis=-1)
    lon, lat = state_accelerations(heading, speed, dt)
    lon_s = savgol(lon, ACCEL_WINDOW, ACCEL_ORDER)
    mag_s = savgol(np.hypot(lon, lat), ACCEL_WINDOW, ACCEL_ORDER)
    return {
        "lon_accel": lon_s,
        "lat_accel": savgol(lat, ACCEL_WINDOW, ACCEL_ORDER),
        "yaw_rate": savgol(heading, YAW_WINDOW, YAW_RATE_ORDER, 1, dt),
        "yaw_accel": savgol(heading, YAW_WINDOW, YAW_ACCEL_ORDER, 2, dt),
        "lon_jerk": savgol(lon_s, JERK_WINDOW, JERK_ORDER, 1, dt),
        "jerk": savgol(mag_s, JERK_WINDOW, JERK_ORDER, 1, dt),
    }


def comfort_violations(heading: np.ndarray, speed: np.ndarray, dt: float = 0.1) -> dict[str, bool | np.ndarray]:
    """Which of nuPlan's six bounds the episode breaks (a sample on a bound breaks it); for
    (..., T) inputs, one bool per leading index."""
    speed = np.asarray(speed, np.float64)
    if speed.shape[-1] < 2:
        return {k: (False if speed.ndim == 1 else np.zeros(speed.shape[:-1], bool)) for k in SIGNALS}
    sig = comfort_signals(heading, speed, dt)
    broken = {k: ~np.all((sig[k] > lo) & (sig[k] < hi), axis=-1) for k, (lo, hi) in BOUNDS.items()}
    return {k: bool(v) if np.ndim(v) == 0 else v for k, v in broken.items()}


def is_comfortable(heading: np.ndarray, speed: np.ndarray, dt: float = 0.1) -> float | np.ndarray:
    """1.0 if no bound is broken, else 0.0 (one per leading index for (..., T) inputs)."""
    broken = np.any(np.stack([np.asarray(v) for v in comfort_violations(heading, speed, dt).values()]), axis=0)
    return float(not broken) if np.ndim(broken) == 0 else (~broken).astype(np.float64)
