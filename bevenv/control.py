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
|jerk| <= 2.0 m/s^3 (nuPlan's trackers have no jerk limit: bevenv keeps below its comfort
bound on longitudinal jerk, 4.13 m/s^3, which a ramp at the bound itself would break). The speed never goes below zero (no reversing).

**Stopping** (nuPlan's ``stopping_velocity`` rule): when both the speed and the plan's speed
at the horizon are at most 0.2 m/s, the tracker brakes at 1 m/s^2 (reached within the jerk
limit) until the ego stands still, a few steps; the LQR law alone only decays towards zero.
nuPlan's stopping controller is proportional (``-0.5 v``), which decays too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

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
    stopping_speed: float = 0.2  # m/s, nuPlan LQRTracker stopping_velocity
    stopping_deceleration: float = 1.0  # m/s^2 held (jerk-limited) until standstill below it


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


def _moved(trajectory: np.ndarray, points_matrix: np.ndarray, heading) -> np.ndarray:
    out = np.array(trajectory, np.float64)
    out[:, :2] = frames.apply(points_matrix, out[:, :2])
    out[:, 2] = heading(out[:, 2])
    return out


def trajectory_to_world(trajectory: np.ndarray, ego_pose: np.ndarray) -> np.ndarray:
    """Ego-frame (x, y, heading, speed) rows into highway-env's world frame."""
    pose = np.asarray(ego_pose, np.float64)
    return _moved(trajectory, frames.ego_to_world_matrix(pose[:2], pose[2]),
                  lambda h: frames.ego_to_world_heading(h, pose[2]))


def trajectory_to_ego(trajectory: np.ndarray, ego_pose: np.ndarray) -> np.ndarray:
    """World-frame rows into the ego frame at ``ego_pose`` (inverse of :func:`trajectory_to_world`)."""
    pose = np.asarray(ego_pose, np.float64)
    return _moved(trajectory, frames.world_to_ego_matrix(pose[:2], pose[2]),
                  lambda h: frames.world_to_ego_heading(h, pose[2]))


# ---------------------------------------------------------------------- motion model
def curvature_of_steering(steering, wheelbase: float):
    """Path curvature (1/m) of highway-env's bicycle at this steering angle (arrays broadcast)."""
    return np.sin(np.arctan(0.5 * np.tan(steering))) / (wheelbase / 2)


def steering_of_curvature(curvature, wheelbase: float):
    """Inverse of :func:`curvature_of_steering` (clipped to what the model can turn)."""
    sin_beta = np.clip(np.asarray(curvature, np.float64) * wheelbase / 2, -0.999, 0.999)
    out = np.arctan(2.0 * np.tan(np.arcsin(sin_beta)))
    return float(out) if out.ndim == 0 else out


def bicycle_step(state: BicycleState, acceleration, steering, wheelbase: float, dt: float = TRAJECTORY_DT) -> BicycleState:
    """One step of highway-env's ``Vehicle.step``: position, then heading, then speed. The
    state's fields may be floats or equal-shaped arrays (a batch of vehicles)."""
    beta = np.arctan(0.5 * np.tan(steering))
    x = state.x + state.speed * np.cos(state.heading + beta) * dt
    y = state.y + state.speed * np.sin(state.heading + beta) * dt
    heading = state.heading + state.speed * np.sin(beta) / (wheelbase / 2) * dt
    return BicycleState(x, y, heading, state.speed + acceleration * dt, steering, acceleration)


# ---------------------------------------------------------------------- the tracker
def _interp_rows(q: np.ndarray, xp: np.ndarray, fp: np.ndarray) -> np.ndarray:
    """``np.interp`` row by row: (P,) or (P, K) queries into (P, M) increasing abscissae."""
    q = np.asarray(q, np.float64)
    flat = q.reshape(len(q), -1)
    m = xp.shape[1]
    if m == 1:
        return np.broadcast_to(fp[:, :1], flat.shape).reshape(q.shape).copy()
    i = np.clip((xp[:, None, :] <= flat[:, :, None]).sum(axis=2) - 1, 0, m - 2)
    x0, x1 = np.take_along_axis(xp, i, 1), np.take_along_axis(xp, i + 1, 1)
    f0, f1 = np.take_along_axis(fp, i, 1), np.take_along_axis(fp, i + 1, 1)
    w = np.clip((flat - x0) / np.maximum(x1 - x0, 1e-12), 0.0, 1.0)
    return (f0 + w * (f1 - f0)).reshape(q.shape)


def _path_errors(x: np.ndarray, y: np.ndarray, heading: np.ndarray, traj: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(lateral error, heading error, arc length of the foot), each (P,), of P poses against
    their paths (P, M, 4) rows; the first segment extends backwards (a path starts 0.1 s ahead)."""
    xy, hp = traj[..., :2], traj[..., 2]
    p = np.stack([x, y], -1)
    seg = np.diff(xy, axis=1)
    length = np.linalg.norm(seg, axis=-1)
    ok = length > 1e-6
    t = ((p[:, None] - xy[:, :-1]) * seg).sum(-1) / np.maximum(length, 1e-6) ** 2
    t[:, 1:] = np.clip(t[:, 1:], 0.0, 1.0)
    t[:, 0] = np.minimum(t[:, 0], 1.0)
    t = np.where(ok, t, 0.0)
    foot = xy[:, :-1] + t[..., None] * seg
    dist = np.where(ok, np.linalg.norm(foot - p[:, None], axis=-1), np.inf)
    i = np.argmin(dist, axis=1)  # 0 for a standing path: its first pose
    rows = np.arange(len(x))
    ti, li = t[rows, i], np.maximum(length[rows, i], 1e-12)
    tangent = np.where(ok[rows, i, None], seg[rows, i] / li[:, None],
                       np.stack([np.cos(hp[:, 0]), np.sin(hp[:, 0])], -1))
    # The rows' headings, interpolated (extrapolated before the first row): a chord's
    # direction would lead a curve's tangent by half the chord's turn.
    h = hp[rows, i] + ti * frames.wrap_angle(hp[rows, i + 1] - hp[rows, i])
    d = p - foot[rows, i]
    cum = np.concatenate([np.zeros((len(x), 1)), np.cumsum(length, axis=1)], axis=1)
    s = cum[rows, i] + ti * length[rows, i]
    return -tangent[:, 1] * d[:, 0] + tangent[:, 0] * d[:, 1], frames.wrap_angle(heading - h), s


def _path_curvature(traj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(arc length, curvature), each (P, M - 1), at the middle of each path segment."""
    ds = np.linalg.norm(np.diff(traj[..., :2], axis=1), axis=-1)
    dh = frames.wrap_angle(np.diff(traj[..., 2], axis=1))
    kappa = np.where(ds > 1e-3, dh / np.maximum(ds, 1e-3), 0.0)
    s = np.concatenate([np.zeros((len(ds), 1)), np.cumsum(ds, axis=1)], axis=1)
    return s[:, :-1] + ds / 2, kappa


def _batch(state: BicycleState) -> BicycleState:
    return BicycleState(*(np.atleast_1d(np.asarray(getattr(state, f), np.float64)) for f in
                          ("x", "y", "heading", "speed", "steering", "acceleration")))


class LQRTracker:
    """Turns a world-frame trajectory into this step's (acceleration, steering) command.

    :meth:`control` takes one state and one (N, 4) trajectory; :meth:`control_batch` and
    :meth:`simulate_batch` take P of each at once (a state of (P,) arrays, (P, N, 4) rows).
    """

    def __init__(self, wheelbase: float, limits: ControlLimits = ControlLimits(), gains: TrackerGains = TrackerGains(),
                 dt: float = TRAJECTORY_DT):
        if wheelbase <= 0:
            raise ValueError(f"wheelbase must be positive, got {wheelbase}")
        self.wheelbase, self.limits, self.gains, self.dt = float(wheelbase), limits, gains, dt

    def longitudinal(self, state: BicycleState, traj: np.ndarray) -> np.ndarray:
        g, lim = self.gains, self.limits
        horizon = g.horizon_steps * self.dt
        p = len(traj)
        times = np.broadcast_to((np.arange(traj.shape[1]) + 1) * self.dt, traj.shape[:2])
        at_horizon = np.full(p, horizon)
        v_ref = _interp_rows(at_horizon, np.c_[np.zeros(p), times], np.c_[state.speed, traj[..., 3]])
        # Where the plan wants the ego at the horizon, along the path from the ego's foot on it.
        _, _, s0 = _path_errors(state.x, state.y, state.heading, traj)
        arc = np.concatenate([np.zeros((p, 1)), np.cumsum(np.linalg.norm(np.diff(traj[..., :2], axis=1), axis=-1), axis=1)], 1)
        s_ref = _interp_rows(at_horizon, times, arc) - s0
        e_v = state.speed - v_ref
        e_s = state.speed * horizon - s_ref
        # argmin_a q_v (e_v + a T)^2 + q_s (e_s + a T^2 / 2)^2 + r a^2
        accel = -(2 * g.q_speed * horizon * e_v + g.q_position * horizon**2 * e_s) / (
            2 * g.q_speed * horizon**2 + g.q_position * horizon**4 / 2 + 2 * g.r_accel)
        # The LQR law is linear in the speed error, so a stop would only decay towards zero
        # (0.05 m/s after 4 s from 6 m/s); below the stopping speed, with a plan that stands
        # still at the horizon, brake the rest of the way instead (nuPlan's stopping rule).
        stopping = (state.speed <= lim.stopping_speed) & (v_ref <= lim.stopping_speed)
        accel = np.where(stopping, -lim.stopping_deceleration, accel)
        step = lim.max_jerk * self.dt
        accel = np.clip(accel, state.acceleration - step, state.acceleration + step)
        accel = np.clip(accel, -lim.max_acceleration, lim.max_acceleration)
        return np.maximum(accel, -state.speed / self.dt)  # stop, do not reverse

    def lateral(self, state: BicycleState, traj: np.ndarray) -> np.ndarray:
        g, lim, dt, L = self.gains, self.limits, self.dt, self.wheelbase
        # highway-env's bicycle moves along heading + slip angle (Euler steps: the chord of a
        # step turns half the step's yaw less): track that course, not the heading.
        beta = np.arctan(0.5 * np.tan(state.steering))
        course = state.heading + beta - state.speed * np.sin(beta) / L * dt
        e_lat, e_head, s0 = _path_errors(state.x, state.y, course, traj)
        s_mid, kappa = _path_curvature(traj)
        v = np.maximum(state.speed, 0.5)  # the errors still respond (slowly) near standstill
        curvature = curvature_of_steering(state.steering, L)
        slope = (curvature_of_steering(state.steering + 1e-4, L) - curvature_of_steering(state.steering - 1e-4, L)) / 2e-4
        # The errors over the horizon are affine in the held steering rate u: e = c + d u.
        c_lat, c_head = e_lat, e_head
        d_lat = d_head = np.zeros_like(e_lat)
        cost_cd = cost_dd = 0.0
        steps = np.arange(g.horizon_steps)
        refs = _interp_rows(s0[:, None] + v[:, None] * steps * dt, s_mid, kappa)  # (P, horizon)
        for k in steps:
            ref = refs[:, k]
            held = (k + 1) * dt  # the steering over step k is steering + u (k + 1) dt
            c_lat, c_head = c_lat + v * dt * c_head, c_head + v * dt * (curvature - ref)
            d_lat, d_head = d_lat + v * dt * d_head, d_head + v * dt * slope * held
            cost_cd = cost_cd + g.q_lateral * c_lat * d_lat + g.q_heading * c_head * d_head
            cost_dd = cost_dd + g.q_lateral * d_lat**2 + g.q_heading * d_head**2
        u = np.clip(-cost_cd / (cost_dd + g.r_steering_rate), -lim.max_steering_rate, lim.max_steering_rate)
        return np.clip(state.steering + u * dt, -lim.max_steering_angle, lim.max_steering_angle)

    def control_batch(self, state: BicycleState, trajectories: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(P,) accelerations and steering angles for P states and (P, N, 4) world trajectories."""
        return self.longitudinal(state, trajectories), self.lateral(state, trajectories)

    def control(self, state: BicycleState, trajectory: np.ndarray) -> tuple[float, float]:
        """(acceleration m/s^2, steering rad) for the next step, within the limits."""
        accel, steering = self.control_batch(_batch(state), np.asarray(trajectory, np.float64)[None])
        return float(accel[0]), float(steering[0])

    def simulate_batch(self, state: BicycleState, trajectories: np.ndarray, steps: int) -> np.ndarray:
        """(P, steps + 1, 4) world rows (x, y, heading, speed) of bicycles tracking P (fixed)
        trajectories from ``state`` (one state, or (P,) arrays): what the env would do with
        each, replanning aside."""
        traj = np.asarray(trajectories, np.float64)
        p = len(traj)
        state = BicycleState(*(np.broadcast_to(np.asarray(getattr(state, f), np.float64), (p,)).copy()
                               for f in ("x", "y", "heading", "speed", "steering", "acceleration")))
        out = [np.stack([state.x, state.y, state.heading, state.speed], -1)]
        for k in range(steps):
            rest = traj[:, min(k, traj.shape[1] - 2):]  # the plan from now on: rows already passed dropped
            accel, steering = self.control_batch(state, rest)
            state = bicycle_step(state, accel, steering, self.wheelbase, self.dt)
            out.append(np.stack([state.x, state.y, state.heading, state.speed], -1))
        return np.stack(out, axis=1)

    def simulate(self, state: BicycleState, trajectory: np.ndarray, steps: int) -> np.ndarray:
        """(steps + 1, 4) world rows of the bicycle tracking one (fixed) trajectory."""
        return self.simulate_batch(state, np.asarray(trajectory, np.float64)[None], steps)[0]
