"""The two-stage controller: an LQR tracker drives a kinematic bicycle along a trajectory.

A planner hands over a trajectory (nuPlan's interface); this module turns it into the
acceleration and steering angle the ego executes over the next 0.1 s, as nuPlan's
``TwoStageController`` (an LQR tracker in front of a kinematic bicycle model) does.

**Trajectories.** ``(N, 4)`` rows ``(x, y, heading, speed)`` at ``t = 0.1, 0.2, ... N *
0.1`` s after the current state, ``N >= 40`` (4 s at 10 Hz). Planners give them in the ego
frame (:mod:`bevenv.frames`: x right, y forward, heading counter-clockwise from +x, so
straight ahead is pi/2); :func:`trajectory_to_world` moves them into highway-env's world
frame, where the tracker works.

**The motion model** is highway-env's own kinematic bicycle (``Vehicle.step``): the centre
of the box is the reference point, slip angle ``beta = atan(tan(steering) / 2)``, yaw rate
``speed * sin(beta) / (wheelbase / 2)``, with the wheelbase the ego's length. It is
integrated exactly as highway-env integrates it, so a plan simulated here is what the env
will do (:func:`simulate`).

**The tracker** (after nuPlan's ``LQRTracker``: decoupled longitudinal and lateral LQR, one
input held over a 1 s tracking horizon):

- longitudinal: the acceleration ``a`` held for ``T`` that minimises
  ``q_speed (v + a T - v_ref(T))^2 + q_position (v T + a T^2 / 2 - s_ref(T))^2 + r_accel a^2``
  (``s_ref(T)``: how far along its path the plan wants the ego at the horizon; nuPlan's
  tracker has only the speed term, which lets a stop overshoot when the plan brakes harder
  than the jerk limit allows);
- lateral: the steering rate ``u`` held over the horizon that minimises the summed
  ``q_lateral e_lat^2 + q_heading e_heading^2`` of the linearised error dynamics
  (``e_lat' = v e_course``, ``e_course' = v (curvature(steering) - curvature_ref)``, the
  course being the heading plus the model's slip angle, linearised in the steering)
  plus ``r_steering_rate u^2``, the reference curvature read ahead along the path.

**Limits** (:class:`ControlLimits`), applied to every command: |acceleration| <= 3.0 m/s^2,
|steering angle| <= pi/3 rad and |steering rate| <= 0.5 rad/s (nuPlan's
``ILQRSolverParameters`` defaults; pi/3 is also its ``KinematicBicycleModel`` limit);
|jerk| <= 3.0 m/s^3 (nuPlan's trackers have no jerk limit: bevenv keeps below its comfort
bound on longitudinal jerk, 4.13 m/s^3, which a ramp at the bound itself would break). The speed never goes below zero (no reversing).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from . import frames

TRAJECTORY_DT = 0.1  # s between trajectory rows
MIN_TRAJECTORY_STEPS = 40  # 4 s at 10 Hz
TRAJECTORY_COLUMNS = ("x", "y", "heading", "speed")


@dataclass(frozen=True)
class ControlLimits:
    max_acceleration: float = 3.0  # m/s^2, nuPlan ILQRSolverParameters.max_acceleration
    max_jerk: float = 2.0  # m/s^3, below nuPlan's comfort bound on longitudinal jerk (4.13)
    max_steering_angle: float = math.pi / 3  # rad, nuPlan max_steering_angle
    max_steering_rate: float = 0.5  # rad/s, nuPlan max_steering_angle_rate


@dataclass(frozen=True)
class TrackerGains:
    horizon_steps: int = 10  # 1 s, nuPlan's tracking_horizon
    q_speed: float = 10.0
    q_position: float = 10.0
    r_accel: float = 0.1
    q_lateral: float = 1.0
    q_heading: float = 10.0
    r_steering_rate: float = 0.1


@dataclass(frozen=True)
class BicycleState:
    """The ego in highway-env's world frame, with its actuators' current commands."""

    x: float
    y: float
    heading: float
    speed: float
    steering: float = 0.0
    acceleration: float = 0.0

    def as_row(self) -> np.ndarray:
        return np.array([self.x, self.y, self.heading, self.speed], np.float64)


# ---------------------------------------------------------------------- trajectories
def check_trajectory(trajectory, space_text: str = "") -> np.ndarray:
    """The trajectory as an (N, 4) float64 array; a clear error for anything else."""
    accepted = (f"an (N, 4) array of ego-frame (x, y, heading, speed) rows at 0.1 s steps, N >= "
                f"{MIN_TRAJECTORY_STEPS} (4 s), finite" + (f"; the action space is {space_text}" if space_text else ""))
    try:
        arr = np.asarray(trajectory, np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"trajectory action {trajectory!r} is not numeric; accepted: {accepted}") from None
    if arr.ndim != 2 or arr.shape[1] != 4 or arr.shape[0] < MIN_TRAJECTORY_STEPS:
        raise ValueError(f"trajectory action of shape {arr.shape}; accepted: {accepted}")
    if not np.isfinite(arr).all():
        raise ValueError(f"trajectory action holds non-finite values; accepted: {accepted}")
    return arr


def trajectory_to_world(trajectory: np.ndarray, ego_pose: np.ndarray) -> np.ndarray:
    """Ego-frame (x, y, heading, speed) rows into highway-env's world frame."""
    pose = np.asarray(ego_pose, np.float64)
    out = np.array(trajectory, np.float64)
    out[:, :2] = frames.apply(frames.ego_to_world_matrix(pose[:2], pose[2]), out[:, :2])
    out[:, 2] = frames.ego_to_world_heading(out[:, 2], pose[2])
    return out


def trajectory_to_ego(trajectory: np.ndarray, ego_pose: np.ndarray) -> np.ndarray:
    """World-frame rows into the ego frame at ``ego_pose`` (inverse of :func:`trajectory_to_world`)."""
    pose = np.asarray(ego_pose, np.float64)
    out = np.array(trajectory, np.float64)
    out[:, :2] = frames.apply(frames.world_to_ego_matrix(pose[:2], pose[2]), out[:, :2])
    out[:, 2] = frames.world_to_ego_heading(out[:, 2], pose[2])
    return out


# ---------------------------------------------------------------------- motion model
def curvature_of_steering(steering: float, wheelbase: float) -> float:
    """Path curvature (1/m) of highway-env's bicycle at this steering angle."""
    return math.sin(math.atan(0.5 * math.tan(steering))) / (wheelbase / 2)


def steering_of_curvature(curvature: float, wheelbase: float) -> float:
    """Inverse of :func:`curvature_of_steering` (clipped to what the model can turn)."""
    sin_beta = float(np.clip(curvature * wheelbase / 2, -0.999, 0.999))
    return math.atan(2.0 * math.tan(math.asin(sin_beta)))


def bicycle_step(state: BicycleState, acceleration: float, steering: float, wheelbase: float,
                 dt: float = TRAJECTORY_DT) -> BicycleState:
    """One step of highway-env's ``Vehicle.step``: position, then heading, then speed."""
    beta = math.atan(0.5 * math.tan(steering))
    x = state.x + state.speed * math.cos(state.heading + beta) * dt
    y = state.y + state.speed * math.sin(state.heading + beta) * dt
    heading = state.heading + state.speed * math.sin(beta) / (wheelbase / 2) * dt
    return BicycleState(x, y, heading, state.speed + acceleration * dt, steering, acceleration)


# ---------------------------------------------------------------------- the tracker
def _path_errors(state: BicycleState, xy: np.ndarray, heading: np.ndarray) -> tuple[float, float, float]:
    """(lateral error, heading error, arc length of the projection) of the state against the
    path through ``xy``; the first segment extends backwards (the path starts 0.1 s ahead)."""
    p = np.array([state.x, state.y])
    seg = np.diff(xy, axis=0)
    length = np.linalg.norm(seg, axis=1)
    ok = length > 1e-6
    if not ok.any():  # a standing trajectory: errors against its single pose
        h = float(heading[0])
        d = p - xy[0]
        return float(-math.sin(h) * d[0] + math.cos(h) * d[1]), float(frames.wrap_angle(state.heading - h)), 0.0
    seg, length, starts = seg[ok], length[ok], xy[:-1][ok]
    h0, h1 = heading[:-1][ok], heading[1:][ok]
    t = np.einsum("ij,ij->i", p - starts, seg) / length**2
    t[1:] = np.clip(t[1:], 0.0, 1.0)
    t[0] = min(t[0], 1.0)
    foot = starts + t[:, None] * seg
    i = int(np.argmin(np.linalg.norm(foot - p, axis=1)))
    tangent = seg[i] / length[i]
    # The rows' headings, interpolated (extrapolated before the first row): a chord's
    # direction would lead a curve's tangent by half the chord's turn.
    h = float(h0[i] + t[i] * frames.wrap_angle(h1[i] - h0[i]))
    d = p - foot[i]
    s = float(np.r_[0.0, np.cumsum(length)][i] + t[i] * length[i])
    return float(-tangent[1] * d[0] + tangent[0] * d[1]), float(frames.wrap_angle(state.heading - h)), s


def _path_curvature(xy: np.ndarray, heading: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(arc length, curvature) at each path row, from the rows' headings."""
    ds = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    dh = frames.wrap_angle(np.diff(heading))
    kappa = np.where(ds > 1e-3, dh / np.maximum(ds, 1e-3), 0.0)
    s = np.r_[0.0, np.cumsum(ds)]
    return s[:-1] + ds / 2, kappa


class LQRTracker:
    """Turns a world-frame trajectory into this step's (acceleration, steering) command."""

    def __init__(self, wheelbase: float, limits: ControlLimits = ControlLimits(), gains: TrackerGains = TrackerGains(),
                 dt: float = TRAJECTORY_DT):
        if wheelbase <= 0:
            raise ValueError(f"wheelbase must be positive, got {wheelbase}")
        self.wheelbase, self.limits, self.gains, self.dt = float(wheelbase), limits, gains, dt

    def longitudinal(self, state: BicycleState, trajectory: np.ndarray) -> float:
        g, lim = self.gains, self.limits
        horizon = g.horizon_steps * self.dt
        times = np.r_[0.0, (np.arange(len(trajectory)) + 1) * self.dt]
        v_ref = float(np.interp(horizon, times, np.r_[state.speed, trajectory[:, 3]]))
        # Where the plan wants the ego at the horizon, along the path from the ego's foot on it.
        _, _, s0 = _path_errors(state, trajectory[:, :2], trajectory[:, 2])
        arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(trajectory[:, :2], axis=0), axis=1))]
        s_ref = float(np.interp(horizon, times[1:], arc)) - s0
        e_v = state.speed - v_ref
        e_s = state.speed * horizon - s_ref
        # argmin_a q_v (e_v + a T)^2 + q_s (e_s + a T^2 / 2)^2 + r a^2
        accel = -(2 * g.q_speed * horizon * e_v + g.q_position * horizon**2 * e_s) / (
            2 * g.q_speed * horizon**2 + g.q_position * horizon**4 / 2 + 2 * g.r_accel)
        step = lim.max_jerk * self.dt
        accel = float(np.clip(accel, state.acceleration - step, state.acceleration + step))
        accel = float(np.clip(accel, -lim.max_acceleration, lim.max_acceleration))
        return max(accel, -state.speed / self.dt)  # stop, do not reverse

    def lateral(self, state: BicycleState, trajectory: np.ndarray) -> float:
        g, lim, dt, L = self.gains, self.limits, self.dt, self.wheelbase
        xy, heading = trajectory[:, :2], trajectory[:, 2]
        # highway-env's bicycle moves along heading + slip angle (Euler steps: the chord of a
        # step turns half the step's yaw less): track that course, not the heading.
        beta = math.atan(0.5 * math.tan(state.steering))
        course = replace(state, heading=state.heading + beta - state.speed * math.sin(beta) / L * dt)
        e_lat, e_head, s0 = _path_errors(course, xy, heading)
        s_mid, kappa = _path_curvature(xy, heading)
        v = max(state.speed, 0.5)  # the errors still respond (slowly) near standstill
        curvature = curvature_of_steering(state.steering, L)
        slope = (curvature_of_steering(state.steering + 1e-4, L) - curvature_of_steering(state.steering - 1e-4, L)) / 2e-4
        # The errors over the horizon are affine in the held steering rate u: e = c + d u.
        c = np.zeros(2)
        d = np.zeros(2)
        c[:] = e_lat, e_head
        cost_cc = cost_cd = cost_dd = 0.0
        q = np.array([g.q_lateral, g.q_heading])
        for k in range(g.horizon_steps):
            ref = float(np.interp(s0 + v * k * dt, s_mid, kappa)) if len(kappa) else 0.0
            held = (k + 1) * dt  # the steering over step k is steering + u (k + 1) dt
            c = np.array([c[0] + v * dt * c[1], c[1] + v * dt * (curvature - ref)])
            d = np.array([d[0] + v * dt * d[1], d[1] + v * dt * slope * held])
            cost_cc += float(q @ (c * c))
            cost_cd += float(q @ (c * d))
            cost_dd += float(q @ (d * d))
        u = -cost_cd / (cost_dd + g.r_steering_rate)
        u = float(np.clip(u, -lim.max_steering_rate, lim.max_steering_rate))
        return float(np.clip(state.steering + u * dt, -lim.max_steering_angle, lim.max_steering_angle))

    def control(self, state: BicycleState, trajectory: np.ndarray) -> tuple[float, float]:
        """(acceleration m/s^2, steering rad) for the next step, within the limits."""
        return self.longitudinal(state, trajectory), self.lateral(state, trajectory)

    def simulate(self, state: BicycleState, trajectory: np.ndarray, steps: int) -> np.ndarray:
        """(steps + 1, 4) world rows (x, y, heading, speed) of the bicycle tracking the
        (fixed) trajectory from ``state``: what the env would do with it, replanning aside."""
        out = [state.as_row()]
        times = (np.arange(len(trajectory)) + 1) * self.dt
        for k in range(steps):
            # The rest of the plan from now on: drop the rows already passed.
            rest = trajectory[times > (k + 0.5) * self.dt]
            if len(rest) < 2:
                rest = trajectory[-2:]
            accel, steering = self.control(state, rest)
            state = bicycle_step(state, accel, steering, self.wheelbase, self.dt)
            out.append(state.as_row())
        return np.array(out)
