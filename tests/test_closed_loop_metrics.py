"""Closed-loop metrics (nuPlan-style), each against hand-worked values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bevenv.eval.metrics import closed_loop as cl
from bevenv.eval.metrics.closed_loop import (
    CollisionType,
    EpisodeTrace,
    boxes_overlap,
    closed_loop_metrics,
    comfort_signals,
    comfort_violations,
    drivable_area_compliance,
    driving_direction_compliance,
    find_collisions,
    is_comfortable,
    make_metric,
    making_progress,
    no_at_fault_collisions_score,
    nuplan_score,
    progress_ratio,
    speed_limit_compliance,
    time_to_collision,
    ttc_within_bound,
    windowed_progress,
)

CAR = np.array([5.0, 2.0])


# ---------------------------------------------------------------------- boxes
def test_box_overlap_by_hand():
    # Two 5 x 2 boxes along x: centres 5.0 m apart touch (counts), 5.01 m apart do not.
    assert boxes_overlap([0, 0], 0.0, 5, 2, [5.0, 0], 0.0, 5, 2)
    assert not boxes_overlap([0, 0], 0.0, 5, 2, [5.01, 0], 0.0, 5, 2)
    # Side by side: 2.0 m apart touch, 2.1 m do not.
    assert boxes_overlap([0, 0], 0.0, 5, 2, [0, 2.0], 0.0, 5, 2)
    assert not boxes_overlap([0, 0], 0.0, 5, 2, [0, 2.1], 0.0, 5, 2)
    # A unit square rotated 45 degrees reaches sqrt(2)/2 = 0.707 m: centres 1.2 m apart meet, 1.22 m not.
    assert boxes_overlap([0, 0], 0.0, 1, 1, [1.2, 0], np.pi / 4, 1, 1)
    assert not boxes_overlap([0, 0], 0.0, 1, 1, [1.22, 0], np.pi / 4, 1, 1)
    # Broadcasting: (3,) results.
    out = boxes_overlap(np.zeros((3, 2)), np.zeros(3), 5, 2, np.array([[4.0, 0], [6.0, 0], [0, 1.5]]), np.zeros(3), 5, 2)
    assert out.tolist() == [True, False, True]


# ---------------------------------------------------------------------- collisions
def _straight(t, x0, v):
    """(t,) positions along +x."""
    return np.stack([x0 + v * 0.1 * np.arange(t), np.zeros(t)], -1)


def _collisions(ego_xy, ego_v, other_xy, other_v, multi=None, other_heading=0.0):
    t = len(ego_xy)
    return find_collisions(ego_xy, np.zeros(t), np.full(t, ego_v), CAR, other_xy[:, None], np.full((t, 1), other_heading),
                           np.full((t, 1), other_v), CAR[None], np.ones((t, 1), bool), multi)


def test_rear_ending_a_slower_car_is_at_fault():
    # Ego at 20 m/s from x=0, the other at 10 m/s from x=10: the gap of 5 m closes at 1 m/step.
    cols = _collisions(_straight(10, 0.0, 20.0), 20.0, _straight(10, 10.0, 10.0), 10.0)
    assert len(cols) == 1 and cols[0].step == 5  # gap 10 - 5 m between centres after 5 steps
    assert cols[0].type == CollisionType.ACTIVE_FRONT and cols[0].at_fault
    assert no_at_fault_collisions_score(cols) == 0.0


def test_being_rear_ended_is_not_at_fault():
    moving = _collisions(_straight(10, 10.0, 10.0), 10.0, _straight(10, 0.0, 20.0), 20.0)
    assert moving[0].type == CollisionType.ACTIVE_REAR and not moving[0].at_fault
    stopped = _collisions(np.tile([10.0, 0.0], (10, 1)), 0.0, _straight(10, 0.0, 20.0), 20.0)
    assert stopped[0].type == CollisionType.STOPPED_EGO and not stopped[0].at_fault
    assert no_at_fault_collisions_score(moving + stopped) == 1.0


def test_hitting_a_stopped_car_is_at_fault():
    cols = _collisions(_straight(10, 0.0, 10.0), 10.0, np.tile([8.0, 0.0], (10, 1)), 0.0)
    assert cols[0].type == CollisionType.STOPPED_TRACK and cols[0].at_fault


def test_front_bumper_contact_is_a_front_collision():
    # Alongside with the fronts level: the bumper segment touches the other box.
    cols = _collisions(_straight(5, 0.0, 10.0), 10.0, _straight(5, 0.0, 10.0) + [0.0, 1.9], 10.0)
    assert cols[0].type == CollisionType.ACTIVE_FRONT and cols[0].at_fault


def test_lateral_collisions_are_at_fault_only_while_straddling_lanes():
    # The other drives alongside, 1 m further back and 1.9 m to the side: the boxes overlap
    # at once, but not at the ego's front bumper.
    ego, other = _straight(5, 0.0, 10.0), _straight(5, 0.0, 10.0) + [-1.0, 1.9]
    kept = _collisions(ego, 10.0, other, 10.0)
    assert kept[0].type == CollisionType.ACTIVE_LATERAL and not kept[0].at_fault
    changing = _collisions(ego, 10.0, other, 10.0, multi=np.ones(5, bool))
    assert changing[0].at_fault


def test_collision_score_counts_objects_once():
    c = lambda kind: cl.Collision(0, 0, CollisionType.STOPPED_TRACK, True, kind)
    assert no_at_fault_collisions_score([c(cl.collision.OBJECT)]) == 0.5
    assert no_at_fault_collisions_score([c(cl.collision.OBJECT)] * 2) == 0.0
    assert no_at_fault_collisions_score([c(cl.collision.VEHICLE)]) == 0.0
    assert no_at_fault_collisions_score([]) == 1.0


def test_each_vehicle_collides_once():
    # Overlapping for several steps is one collision.
    cols = _collisions(_straight(10, 0.0, 10.0), 10.0, np.tile([4.0, 0.0], (10, 1)), 0.0)
    assert len(cols) == 1 and cols[0].step == 0


# ---------------------------------------------------------------------- drivable area, direction
def test_drivable_area_threshold():
    assert drivable_area_compliance(np.array([[0, 0, 0.2, 0.3]])) == 1.0
    assert drivable_area_compliance(np.array([[0, 0, 0, 0], [0, 0.31, 0, 0]])) == 0.0


def test_driving_direction_by_hand():
    lane = np.zeros(21, np.int64)
    forward = np.arange(21) * 1.0
    assert driving_direction_compliance(lane, forward) == 1.0
    # 0.3 m backwards a step: the window (nuPlan's slice [t - 10, t]) holds 11 increments,
    # 3.3 m, between 2 and 6 m -> 0.5.
    assert windowed_progress(lane, -0.3 * np.arange(21))[-1] == pytest.approx(-3.3)
    assert driving_direction_compliance(lane, -0.3 * np.arange(21)) == 0.5
    assert driving_direction_compliance(lane, -0.7 * np.arange(21)) == 0.0
    # A lane change resets the arc length: a jump to another lane is not driving backwards.
    jump = np.r_[np.arange(10) * 1.0 + 50.0, np.arange(11) * 1.0]
    assert driving_direction_compliance(np.r_[np.zeros(10), np.ones(11)].astype(int), jump) == 1.0
    assert driving_direction_compliance(np.zeros(21, int), jump) == 0.0


# ---------------------------------------------------------------------- progress, speed limit
def test_progress_ratio_by_hand():
    assert progress_ratio(50.0, 100.0) == 0.5
    assert progress_ratio(150.0, 100.0) == 1.0
    assert progress_ratio(-5.0, 100.0) == 0.0
    assert progress_ratio(1.0, 0.5) == 0.5  # the reference's 0.5 m is floored at nuPlan's 2 m
    assert making_progress(0.2) == 1.0 and making_progress(0.19) == 0.0


def test_speed_limit_compliance_by_hand():
    # 11 steps (1 s) at 32 m/s in a 30 m/s lane: loss = 11 * 2 * 0.1 / (2.23 * 1.0).
    assert speed_limit_compliance(np.full(11, 32.0), np.full(11, 30.0)) == pytest.approx(1 - 2.2 / 2.23)
    assert speed_limit_compliance(np.full(11, 29.0), np.full(11, 30.0)) == 1.0
    assert speed_limit_compliance(np.full(11, 40.0), np.full(11, 30.0)) == 0.0
    assert speed_limit_compliance(np.full(11, 40.0), np.full(11, np.nan)) == 1.0  # unknown limit


# ---------------------------------------------------------------------- time to collision
def _ttc(ego_v, other_x, other_v, other_y=0.0, scope=None):
    return time_to_collision(np.zeros((1, 2)), np.zeros(1), np.array([ego_v]), CAR, np.array([[[other_x, other_y]]]),
                             np.zeros((1, 1)), np.array([[other_v]]), CAR[None], np.ones((1, 1), bool), scope)[0]


def test_ttc_by_hand():
    # 20 m between centres, 15 m of gap, closing at 10 m/s: contact after 1.5 s.
    assert _ttc(10.0, 20.0, 0.0) == pytest.approx(1.5)
    # 10 m between centres, 5 m gap at 10 m/s: 0.5 s, below nuPlan's 0.95 s bound.
    assert _ttc(10.0, 10.0, 0.0) == pytest.approx(0.5)
    assert ttc_within_bound(np.array([np.inf, 1.5])) == 1.0 and ttc_within_bound(np.array([0.5])) == 0.0
    # Beyond the 2.9 s projection, or opening up: no TTC.
    assert _ttc(10.0, 40.0, 0.0) == math.inf and _ttc(10.0, 20.0, 12.0) == math.inf
    # A faster vehicle closing from behind is not the ego's TTC; nor when the ego stands still.
    assert _ttc(10.0, -20.0, 20.0) == math.inf and _ttc(0.0, 10.0, 0.0) == math.inf


def test_ttc_lateral_scope():
    # A stopped car 6 m ahead and 2 m to the side (18 degrees off the heading: "ahead"), and
    # one 2 m ahead and 3 m to the side (56 degrees: only while straddling lanes or in a junction).
    assert _ttc(10.0, 6.0, 0.0, other_y=1.9) == pytest.approx(0.1)
    assert _ttc(10.0, 2.0, 0.0, other_y=1.9, scope=None) == math.inf
    assert _ttc(10.0, 2.0, 0.0, other_y=1.9, scope=np.array([True])) == pytest.approx(0.1)


# ---------------------------------------------------------------------- comfort
def test_comfort_by_hand():
    t = np.arange(40) * 0.1
    assert is_comfortable(np.zeros(40), np.full(40, 20.0)) == 1.0
    assert comfort_violations(np.zeros(40), 10.0 + 2.0 * t)["lon_accel"] is False
    assert comfort_violations(np.zeros(40), 10.0 + 3.0 * t)["lon_accel"] is True  # above 2.40 m/s^2
    assert comfort_violations(np.zeros(40), 20.0 - 4.0 * t)["lon_accel"] is False  # within -4.05
    # Circling at 0.9 rad/s is fine at 5 m/s (4.5 m/s^2 lateral), not at 6 m/s (5.4 m/s^2).
    assert not any(comfort_violations(0.9 * t, np.full(40, 5.0)).values())
    v = comfort_violations(0.9 * t, np.full(40, 6.0))
    assert v["lat_accel"] and not v["yaw_rate"]
    assert comfort_violations(1.0 * t, np.full(40, 1.0))["yaw_rate"]  # above 0.95 rad/s


def _speeds_with_acceleration_step(a: float, v0: float = 20.0, n: int = 60, at: int = 20) -> np.ndarray:
    """Constant speed v0, then constant acceleration a from step ``at`` on (0.1 s steps)."""
    k = np.arange(n)
    return v0 + a * 0.1 * np.clip(k - at, 0, None)


def test_comfort_acceleration_step_passes_like_nuplan():
    # 0 -> 2 m/s^2 at 20 m/s: the acceleration jumps by 2 in one step. nuPlan smooths it over
    # 8 samples, then differentiates over 15: the peak jerk of an order-2 Savitzky-Golay slope
    # on a unit step is sum(k, k=1..7) / sum(k^2, k=-7..7) / dt = 28 / 280 / 0.1 = 1 per m/s^2,
    # about 2.0 m/s^3 here (a window-5 derivative would give 5.2 > 4.13 and fail).
    speed = _speeds_with_acceleration_step(2.0)
    sig = comfort_signals(np.zeros_like(speed), speed)
    assert np.abs(sig["lon_jerk"]).max() == pytest.approx(2.0, abs=0.05)
    assert np.abs(sig["jerk"]).max() == pytest.approx(2.0, abs=0.05)
    assert sig["lon_accel"][-1] == pytest.approx(2.0)
    assert is_comfortable(np.zeros_like(speed), speed) == 1.0


def test_comfort_constant_five_fails():
    speed = 10.0 + 5.0 * 0.1 * np.arange(60)
    v = comfort_violations(np.zeros(60), speed)
    assert v["lon_accel"] and not v["lon_jerk"] and not v["jerk"]
    assert is_comfortable(np.zeros(60), speed) == 0.0


def test_comfort_steady_turn_has_zero_jerk():
    # 10 m/s at 0.3 rad/s: 3 m/s^2 lateral, constant, so the acceleration magnitude is constant.
    t = np.arange(60) * 0.1
    sig = comfort_signals(0.3 * t, np.full(60, 10.0))
    assert np.abs(sig["jerk"]).max() < 1e-6 and np.abs(sig["lon_jerk"]).max() < 1e-6
    assert np.abs(sig["yaw_accel"]).max() < 1e-6
    assert sig["lat_accel"] == pytest.approx(np.full(60, 3.0))
    assert sig["yaw_rate"] == pytest.approx(np.full(60, 0.3))


def test_comfort_bounds_are_strict():
    # Exactly 2.40 m/s^2 sits on nuPlan's bound, which (min < value < max) rejects.
    speed = 10.0 + 2.40 * 0.1 * np.arange(40)
    assert comfort_violations(np.zeros(40), speed)["lon_accel"] is True
    speed = 10.0 + 2.39 * 0.1 * np.arange(40)
    assert comfort_violations(np.zeros(40), speed)["lon_accel"] is False


def test_comfort_short_episodes_do_not_raise():
    assert is_comfortable(np.zeros(1), np.full(1, 5.0)) == 1.0
    assert is_comfortable(np.zeros(3), np.array([5.0, 5.1, 5.2])) == 1.0


# ---------------------------------------------------------------------- score, aggregate
def test_nuplan_score_by_hand():
    scores = {"no_at_fault_collisions": 1.0, "drivable_area_compliance": 1.0, "driving_direction_compliance": 1.0,
              "making_progress": 1.0, "progress": 0.5, "ttc_within_bound": 1.0, "speed_limit_compliance": 1.0,
              "comfortable": 0.0}
    assert nuplan_score(scores) == pytest.approx((5 * 0.5 + 5 + 4 + 0) / 16)
    assert nuplan_score({**scores, "driving_direction_compliance": 0.5}) == pytest.approx(0.5 * 11.5 / 16)
    assert nuplan_score({**scores, "drivable_area_compliance": 0.0}) == 0.0
    with pytest.raises(ValueError, match="needs"):
        nuplan_score({"progress": 1.0})


def _trace(t=30, ego_v=10.0, other_x=None):
    ego = _straight(t, 0.0, ego_v)
    n = 0 if other_x is None else 1
    others = np.tile([other_x or 0.0, 0.0], (t, n, 1)).reshape(t, n, 2)
    return EpisodeTrace(
        ego_xy=ego, ego_heading=np.zeros(t), ego_speed=np.full(t, ego_v), ego_size=CAR,
        others_xy=others, others_heading=np.zeros((t, n)), others_speed=np.zeros((t, n)), others_size=np.tile(CAR, (n, 1)),
        others_present=np.ones((t, n), bool), others_kind=np.zeros(n, np.int64), ego_multi_lane=np.zeros(t, bool),
        ego_in_junction=np.zeros(t, bool), corner_off_road=np.zeros((t, 4)), lane_id=np.zeros(t, np.int64),
        lane_s=ego[:, 0], progress=np.r_[0.0, np.diff(ego[:, 0])], speed_limit=np.full(t, 20.0),
    )


def test_closed_loop_metrics_on_a_trace():
    free = closed_loop_metrics(_trace(), reference_progress_m=29.0 * 2)  # the ego drove 29 m of the reference's 58
    assert free["progress_m"] == pytest.approx(29.0)
    assert free["progress"] == pytest.approx(0.5) and free["collision"] == 0.0
    assert free["score"] == pytest.approx((5 * 0.5 + 5 + 4 + 2) / 16)
    crash = closed_loop_metrics(_trace(other_x=20.0), reference_progress_m=29.0)  # a stopped car at x = 20
    assert crash["collision"] == 1.0 and crash["at_fault_collision"] == 1.0 and crash["score"] == 0.0
    assert crash["ttc_within_bound"] == 0.0 and crash["min_ttc_s"] == 0.0
    assert math.isnan(closed_loop_metrics(_trace(), None)["score"])
    assert make_metric("progress_m")(_trace()) == pytest.approx(29.0)
    with pytest.raises(ValueError, match="unknown closed-loop metric"):
        make_metric("minADE_6")


def test_trace_round_trip(tmp_path):
    trace = _trace(other_x=20.0)
    trace.save(tmp_path / "t.npz")
    back = EpisodeTrace.load(tmp_path / "t.npz")
    assert back.num_steps == trace.num_steps and np.array_equal(back.others_xy, trace.others_xy) and back.dt == trace.dt


def test_crashes_flagged_between_steps_count():
    # highway-env flags a crash when the boxes would meet within the next step, then pushes
    # them apart: the recorded boxes never overlap. Ego at 10 m/s, a stopped car 5.9 m ahead
    # (0.9 m gap, closed within 0.1 s); at step 1 both are flagged and 0.5 m apart again.
    ego = np.array([[0.0, 0.0], [0.6, 0.0]])
    other = np.array([[[5.9, 0.0], [40.0, 5.0]], [[6.2, 0.0], [40.0, 5.0]]])  # a second, far-away vehicle
    args = (ego, np.zeros(2), np.array([10.0, 0.0]), CAR, other, np.zeros((2, 2)), np.zeros((2, 2)), np.tile(CAR, (2, 1)),
            np.ones((2, 2), bool))
    assert find_collisions(*args) == []  # the boxes alone show nothing
    flags = dict(ego_crashed=np.array([False, True]), others_crashed=np.array([[False, False], [True, True]]))
    cols = find_collisions(*args, **flags)
    assert [(c.step, c.track, c.type, c.at_fault) for c in cols] == [(1, 0, CollisionType.STOPPED_TRACK, True)]
